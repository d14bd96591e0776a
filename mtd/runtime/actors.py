"""The Ray actors: env actors, replay shards and the learner.

Everything here is a plain class; :mod:`mtd.runtime.driver` wraps them with ``ray.remote`` and
the resources, restart policy and placement of the run. Each one is built from plain
arguments (the config as a dict, the env spec, the run directory), never from live objects.

No pickle on the data path: episode records (env actor -> shard), batches (shard -> learner)
and published weights (learner -> env and eval actors) cross Ray as the bytes of
:func:`mtd.records.encode` (msgpack, NumPy arrays as an ext type, CRC32), which Ray passes as
msgpack; everything else that crosses (sizes, stats lines, status) is plain ints, floats,
strings, lists and dicts, which Ray also serializes with msgpack, not pickle. (The one
non-plain value is the ``ObjectRef`` of the published weights, a reference that Ray
serializes itself; the weights behind it are bytes.)
"""

from __future__ import annotations

import collections
import os
import time
from pathlib import Path

import numpy as np
import ray

from mtd import runlog
from mtd.atomic import make_dirs, remove_stale_temps
from mtd.config import config_from_dict, learner_threads
from mtd.envs import make_env
from mtd.loop import Collector
from mtd.records import decode, encode
from mtd.replay import NoCandidateError, ReplayShard, parse_strategy

CHECKPOINT = "latest.ckpt"
LEARNER_STATE = "learner.json"


def _restarted() -> int:
    """1 when this actor process is a restart after a crash (new env seeds then); 0 outside
    Ray (plain-Python use), where asking for the runtime context would start a local Ray."""
    if not ray.is_initialized():
        return 0
    try:
        return int(ray.get_runtime_context().was_current_actor_reconstructed)
    except Exception:  # not inside an actor (plain-Python tests)
        return 0


def actor_seeds(seed: int, index: int, segment: int, nonce: int, envs: int) -> list[int]:
    """``envs`` env seeds and the actor's own seed (last) for env actor ``index`` of a run
    with ``seed``, in its ``segment``-th start (0, then one more per ``--resume``; ``nonce``
    is nonzero for an actor Ray restarted). Hashed together by NumPy's ``SeedSequence``, so no
    two of these tuples share a seed (up to 32-bit collisions): the arithmetic seeds before
    the fifteenth session made a resumed seed 0 replay seed 1's worlds, shifted by 3."""
    state = np.random.SeedSequence([int(seed), int(index), int(segment), int(nonce)])
    return [int(v) for v in state.generate_state(envs + 1)]


# kept apart from the env actors' four-number tuples
SHARD_STREAM, LEARNER_STREAM, EVAL_STREAM = 1, 2, 3


def stream_seeds(stream: int, seed: int, index: int, segment: int, nonce: int,
                 n: int = 1) -> list[int]:
    """``n`` seeds of shard ``index``'s sampling (``SHARD_STREAM``), of the learner's batch
    split (``LEARNER_STREAM``, index 0) or of evaluation round ``index`` (``EVAL_STREAM``:
    its envs and its policy's sampling) in a run with ``seed``, its ``segment``-th start and a
    restart ``nonce`` (0 for a first start), hashed as :func:`actor_seeds` does. Until the
    twenty-first session these were ``seed * 100 + i``, ``seed`` and ``seed * 7 + 100_003 +
    1000 * round`` (+7919 and +31 after a restart): every ``--resume`` and every restart drew
    the same sample indices again and evaluated on the first rounds' worlds again, and seed 1's
    shard 0 was seed 0's shard 100."""
    state = np.random.SeedSequence([int(seed), int(index), int(segment), int(nonce),
                                    int(stream)])
    return [int(v) for v in state.generate_state(n)]


def stream_seed(stream: int, seed: int, index: int, segment: int, nonce: int) -> int:
    """The first of :func:`stream_seeds`."""
    return stream_seeds(stream, seed, index, segment, nonce)[0]


def _restart_nonce() -> int:
    """0 in a first start; for an actor Ray restarted, a random 56-bit number (plus one), so
    no two restarts draw the same seeds (a time-based nonce repeated for two restarts in one
    second, or 1000 s apart)."""
    return _restarted() * (1 + int.from_bytes(os.urandom(7), "little"))


def policy_lags(versions, version: int) -> np.ndarray:
    """Policy lag, ``version`` minus each of ``versions`` (the learner versions episodes were
    collected with), of those collected with learned weights. Left out: version 0 (the random
    prefill, the initial weights), and a version above ``version``, which only a learner
    restored from an older checkpoint sees: that episode came from the dead learner's
    discarded updates, and its lag would read negative. The learner's lag of replayed rows,
    the driver's of finished episodes and ``summary.json``'s all follow this rule."""
    versions = np.asarray(versions, dtype=np.int64)
    return version - versions[(versions > 0) & (versions <= version)]


class EnvActor:
    """Steps ``run.envs_per_actor`` envs with a CPU policy copy and streams episodes to replay.

    Random actions until the learner publishes its first weights (prefill); afterwards the
    newest published weights, picked up between steps without blocking (the actor keeps one
    ``latest`` long poll in flight and looks at it with a zero timeout, then lets Ray fetch the
    announced weights to its node, ``ray.wait(fetch_local=True)`` with a zero timeout, and
    takes them once they are there). Where the run already
    has learned weights (a resumed run, or this actor restarted after the first update) it
    waits for them before its first step instead of acting at random. Finished episodes go to
    the shards round-robin (at most ``max_pending`` sends in flight: a slow shard slows the
    actor down instead of growing a queue), their stats lines to the coordinator.

    ``segment`` counts the run's starts (0, then one more per ``--resume``), so a resumed run
    plays new worlds rather than its first episodes' again.
    """

    def __init__(self, index: int, cfg: dict, spec: dict, coordinator, shards: list,
                 seed: int, max_pending: int = 4, segment: int = 0):
        import torch

        torch.set_num_threads(1)
        self.index = index
        self.cfg = config_from_dict(cfg)
        self.spec = spec
        self.coordinator = coordinator
        self.shards = shards
        self.max_pending = max_pending
        # a restarted actor: new worlds
        *env_seeds, base = actor_seeds(seed, index, segment, _restart_nonce(),
                                       self.cfg.run.envs_per_actor)
        envs = [make_env(self.cfg.env, seed=s) for s in env_seeds]
        self.collector = Collector(envs, seed=base)
        self.seed = base  # of its random actions and policy sampling: each actor its own
        self.policy = None
        self.version = 0
        self.epoch = None  # the learner epoch of the weights held (None: none held)
        self._latest = None
        self._incoming = None  # a latest() answer whose weights are still on their way
        self._retry_at = 0.0  # no weights query before this time (after lost weights)
        self._pending = collections.deque()
        self._next_shard = index % len(shards)
        self.episodes = 0

    def info(self) -> dict:
        ctx = ray.get_runtime_context()
        return {"index": self.index, "node_id": ctx.get_node_id(), "pid": os.getpid(),
                "version": self.version, "steps": self.collector.steps,
                "episodes": self.episodes}

    def _poll_weights(self) -> None:
        if self._incoming is not None:  # weights announced: taken once they are on this node
            (ref,) = self._incoming[1]
            ready, _ = ray.wait([ref], timeout=0, fetch_local=True)
            if ready:
                answer, self._incoming = self._incoming, None
                self._take(answer)
            return
        if self._latest is None:
            if time.monotonic() >= self._retry_at:
                self._latest = self.coordinator.latest.remote(self.version,
                                                              have_epoch=self.epoch)
            return
        ready, _ = ray.wait([self._latest], timeout=0)
        if not ready:
            return
        answer, self._latest = ray.get(self._latest), None
        if answer is not None:
            # the weights (56 MB at paper size) are fetched while the envs step on: a plain
            # ray.get here held the stepping loop for the transfer from the learner's node
            self._incoming = answer
            self._poll_weights()

    def _take(self, answer) -> None:
        """Acts with the weights of a ``latest`` answer (None: nothing new)."""
        if answer is None:
            return
        version, (ref,), epoch = answer
        weights = _fetch_weights(ref)
        if weights is None:  # the learner that put them died: keep acting, ask again soon
            self._retry_at = time.monotonic() + 1.0
            return
        if self.policy is None:
            self.policy = self._make_policy()
        self.policy.set_weights(weights)
        self.version = self.collector.policy_version = int(version)
        self.epoch = int(epoch)

    def _make_policy(self):
        """The actor's policy copy, its sampling generator seeded with the actor's own seed:
        with one seed for all (Policy's default), every actor and every restart drew the same
        numbers at its n-th call, and near-uniform action probabilities made actors in
        different worlds take the same action three times in four."""
        from mtd.model import Policy

        return Policy(self.cfg, self.spec["num_tasks"], self.spec["num_actions"],
                      self.spec["image_shape"], seed=self.seed)

    def _send(self, finished: list) -> None:
        lines = []
        for item in finished:
            shard = self.shards[self._next_shard]
            self._next_shard = (self._next_shard + 1) % len(self.shards)
            # A random key per episode: a shard that Ray retries this add on stores it once.
            key = np.asarray(int.from_bytes(os.urandom(8), "little") >> 1, np.int64)
            self._pending.append(shard.add.remote(encode({**item.record, "episode_key": key})))
            lines.append(runlog.episode_stats(
                item.record, item.info.get("achievements"), self.spec["task_names"], 0,
                int(item.record.get("policy_version", 0)), extra={"actor": self.index}))
        self.episodes += len(finished)
        if lines:
            self.coordinator.report_episodes.remote(lines)
        while len(self._pending) > self.max_pending:
            ray.get(self._pending.popleft())

    def _wait_for_learned_weights(self) -> None:
        """While the run has learned weights (the coordinator counts updates) that this actor
        lacks: wait for them, re-checking every second (a restarting learner publishes its
        checkpoint's weights at once; one restored from no checkpoint resets the count to 0)."""
        while self.policy is None and ray.get(self.coordinator.expects_weights.remote()):
            wait = self._retry_at - time.monotonic()
            if wait > 0:  # the weights held were a dead learner's: latest() answers them at
                time.sleep(wait)  # once, and this asked 20,000 times a second
            self._take(ray.get(self.coordinator.latest.remote(self.version, timeout=1.0,
                                                              have_epoch=self.epoch)))

    def run(self) -> dict:
        """Steps until the coordinator grants no more steps; returns :meth:`info`."""
        unit = len(self.collector.envs)
        self._wait_for_learned_weights()
        while True:
            granted = ray.get(self.coordinator.acquire_steps.remote(16 * unit, unit))
            if granted <= 0:
                break
            for _ in range(granted // unit):
                self._poll_weights()
                self._send(self.collector.step(self.policy))
        for ref in self._pending:
            ray.get(ref)
        self._pending.clear()
        return self.info()


class EvalActor:
    """Greedy evaluation episodes (``run.eval_every`` > 0): every ``eval_every`` learner updates
    it takes the newest weights and plays ``run.eval_episodes`` episodes with the greedy
    policy. Their stats lines carry ``mode: "eval"`` and go to ``eval.jsonl``; they do not count
    towards the env-step budget and never enter replay. The round that follows learner update
    ``k * eval_every`` plays the worlds of round ``k`` (:func:`stream_seeds`), and two runs
    with one seed evaluate their same rounds on the same worlds. A resumed run's first round
    is the one after its restored update count's next multiple of ``eval_every``, so it goes
    on to new worlds; a restarted evaluator plays the round of the newest weights, which
    repeats the last round's worlds when it had finished that round before it died."""

    def __init__(self, cfg: dict, spec: dict, coordinator, seed: int, updates: int = 0):
        import torch

        from mtd.model import Policy

        torch.set_num_threads(1)
        self.cfg = config_from_dict(cfg)
        self.spec, self.coordinator = spec, coordinator
        self.seed = seed
        self.policy = Policy(self.cfg, spec["num_tasks"], spec["num_actions"],
                             spec["image_shape"], seed=seed)
        self.rounds = 0
        # a resumed run (``updates`` restored) evaluated its last round's worlds again first
        self.first_at = (int(updates) // self.cfg.run.eval_every + 1) * self.cfg.run.eval_every

    def round_seeds(self, version: int) -> list[int]:
        """The env seeds of the round after update ``version``, and its sampling seed (last)."""
        n = self.cfg.run.eval_episodes
        return stream_seeds(EVAL_STREAM, self.seed, version // self.cfg.run.eval_every, 0, 0,
                            n + 1)

    def _play(self, version: int) -> list[dict]:
        n = self.cfg.run.eval_episodes
        *env_seeds, base = self.round_seeds(version)
        collector = Collector([make_env(self.cfg.env, seed=s) for s in env_seeds], base)
        self.policy.generator.manual_seed(base)  # the latent's samples: the round's own
        collector.policy_version = version
        lines, done = [], [False] * n
        while not all(done):
            for item in collector.step(self.policy, greedy=True):
                if not done[item.env_index]:
                    done[item.env_index] = True
                    lines.append(runlog.episode_stats(
                        item.record, item.info.get("achievements"), self.spec["task_names"], 0,
                        version, mode="eval"))
        self.rounds += 1
        return lines

    def run(self) -> int:
        every = self.cfg.run.eval_every
        next_at = self.first_at
        while True:
            status = ray.get(self.coordinator.status.remote())
            if status["stopped"] or status["done"]:
                return self.rounds
            answer = ray.get(self.coordinator.latest.remote(0, timeout=0))
            if answer is None or answer[0] < next_at:
                time.sleep(1.0)
                continue
            version, (ref,), _ = answer
            weights = _fetch_weights(ref)
            if weights is None:  # lost with a killed learner; its restart publishes anew
                time.sleep(1.0)
                continue
            self.policy.set_weights(weights)
            self.coordinator.report_episodes.remote(self._play(version))
            next_at = (version // every + 1) * every


def _fetch_weights(ref):
    """The published weights behind ``ref``, or None when they were lost: a ``ray.put``
    object dies with its owner, the learner, and a learner killed between publishing and this
    fetch leaves a dead reference in the coordinator until its restart publishes again."""
    try:
        return decode(ray.get(ref))
    except ray.exceptions.ObjectLostError:  # OwnerDiedError among them
        return None


class ShardActor:
    """Hosts one :class:`~mtd.replay.ReplayShard` persisted under ``directory``; samples with the
    run's strategy (and ``replay.prioritize_ends`` weighting) inside the shard. A restarted
    shard reloads its episodes from disk."""

    def __init__(self, capacity: int, directory: str, strategy: str, seed: int,
                 prioritize_ends: bool = False, index: int = 0, segment: int = 0,
                 num_actions: int | None = None, num_tasks: int | None = None,
                 image_shape=None):
        self.strategy = parse_strategy(strategy)
        self.prioritize_ends = bool(prioritize_ends)
        self.shard = ReplayShard(capacity, directory=directory, seed=stream_seed(
            SHARD_STREAM, seed, index, segment, _restart_nonce()), num_actions=num_actions,
            num_tasks=num_tasks, image_shape=image_shape)

    def add(self, data: bytes) -> int:
        """Stores one episode sent as ``mtd.records.encode(record)``; returns its id."""
        return self.shard.add_encoded(data)

    def size(self) -> dict:
        return {"steps": int(self.shard.num_steps), "episodes": int(self.shard.num_episodes)}

    def sample(self, batch: int, length: int) -> list:
        """``[encoded batch, size]``: the batch dict as ``mtd.records.encode`` bytes, and
        :meth:`size`; ``[None, size]`` while the shard holds no episode, and with
        ``size["candidates"]`` False while none of its windows has a candidate task under the
        strategy (the learner then samples the other shards). A list, not a tuple: Ray's
        msgpack serializer hands tuples to pickle."""
        if self.shard.num_episodes == 0 or batch <= 0:
            return [None, self.size()]
        try:
            out = self.shard.sample(batch, length, self.strategy,
                                    prioritize_ends=self.prioritize_ends)
        except NoCandidateError as exc:
            return [None, {**self.size(), "candidates": False, "error": str(exc)}]
        return [encode(out), self.size()]

    def stats(self) -> dict:
        """The shard's :meth:`~mtd.replay.ReplayShard.stats` and the node it runs on (None
        outside Ray, where asking for the runtime context would start a local Ray)."""
        node = ray.get_runtime_context().get_node_id() if ray.is_initialized() else None
        return {**self.shard.stats(), "node_id": node}


def _split(batch: int, sizes: list[int], rng) -> list[int]:
    """Shares of a batch per shard, proportional to ``sizes``: the steps each holds (windows
    uniform over (episode, start) pairs, about one per step), or its episodes under
    ``replay.prioritize_ends`` (episodes equally likely across shards)."""
    sizes = np.asarray(sizes, float)
    if sizes.sum() <= 0:
        return [0] * len(sizes)
    return rng.multinomial(batch, sizes / sizes.sum()).tolist()


def _concat(parts: list[dict]) -> dict:
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}


class Learner:
    """Trains the agent on batches gathered from the shards, rate-limited by the coordinator.

    Keeps the next batch in flight while it trains, publishes actor weights with one
    ``ray.put`` every ``run.broadcast_every`` updates, checkpoints every
    ``run.checkpoint_every`` updates and at the end, writes TensorBoard scalars under
    ``tb/learner``. A restarted learner loads the last checkpoint and tells the coordinator its
    update count, so the run goes on from there.
    """

    def __init__(self, cfg: dict, spec: dict, run_dir: str, coordinator, shards: list,
                 seed: int, device: str | None = None, segment: int = 0):
        import torch

        from mtd.model import Agent

        self.cfg = config_from_dict(cfg)
        torch.set_num_threads(learner_threads(self.cfg.run))
        self.run_dir = Path(run_dir)
        self.ckpt_dir = self.run_dir / runlog.CHECKPOINT_DIR
        make_dirs(self.ckpt_dir)
        remove_stale_temps(self.ckpt_dir, (CHECKPOINT, LEARNER_STATE))  # saves killed mid-way
        self.coordinator, self.shards = coordinator, shards
        self.rng = np.random.default_rng(stream_seed(LEARNER_STREAM, seed, 0, segment,
                                                     _restart_nonce()))
        self.agent = Agent(self.cfg, spec["num_tasks"], spec["num_actions"],
                           spec["image_shape"], device=device, seed=seed)
        self.restored = False
        if (self.ckpt_dir / CHECKPOINT).is_file():
            self.agent.load(self.ckpt_dir / CHECKPOINT)
            self.restored = True
        self.epoch = ray.get(coordinator.restore.remote(self.agent.updates))
        self._updates0 = self.agent.updates  # restored ones: not this process's
        self._writer = None
        self._sizes: list[int] | None = None  # steps (or episodes) per shard, last reported
        self._size_key = "episodes" if self.cfg.replay.prioritize_ends else "steps"
        self._requests = 0
        self._barren: dict[int, str] = {}  # shards without a candidate window: why
        self.wait_s = 0.0
        self.train_s = 0.0

    @property
    def writer(self):
        if self._writer is None:
            # a restarted learner goes on from its checkpoint (or from 0 without one): the
            # steps its predecessor logged after that (training thrown away) are purged from
            # TensorBoard's view, which otherwise drew both histories over the same updates
            # (the curves zig-zagged); every writer marks, see runlog.tb_writer
            self._writer = runlog.tb_writer(self.run_dir / runlog.TB_DIR / "learner",
                                            self._updates0)
        return self._writer

    def _request(self) -> list:
        """Sample calls for the next batch, shared out by the steps (under
        ``replay.prioritize_ends``: the episodes) each shard holds. Sizes come back with every
        sample reply; the shards are polled only while one holds nothing yet, and every 50
        batches (so a shard left out is seen again). A shard whose episodes have no candidate
        window under the strategy is left out until then; when every shard holding episodes
        is, the strategy cannot be sampled and the learner fails with the shards' reason."""
        self._requests += 1
        if self._sizes is None or 0 in self._sizes or self._requests % 50 == 0:
            self._sizes = [s[self._size_key]
                           for s in ray.get([s.size.remote() for s in self.shards])]
        if self._requests % 50 == 0:
            self._barren.clear()
        sizes = [0 if i in self._barren else n for i, n in enumerate(self._sizes)]
        if self._barren and not any(sizes):
            raise NoCandidateError(f"no replay shard can be sampled: "
                                   f"{'; '.join(self._barren.values())}")
        shares = _split(self.cfg.replay.batch, sizes, self.rng)
        return [(i, self.shards[i].sample.remote(n, self.cfg.replay.length))
                for i, n in enumerate(shares) if n > 0]

    def _gather(self, pending) -> dict | None:
        """The batch of ``pending``'s parts; None when a part is missing (the caller asks
        again, without a shard that turned out to have no candidate window)."""
        parts, whole = [], True
        for (i, _), (part, size) in zip(pending, ray.get([ref for _, ref in pending])):
            self._sizes[i] = size[self._size_key]
            if part is not None:
                parts.append(decode(part))
            else:  # no candidate window, or emptied (its directory lost): not a short batch
                whole = False
                if size.get("candidates", True) is False:
                    self._barren[i] = f"shard {i}: {size['error']}"
        return _concat(parts) if parts and whole else None

    def _wait_for_data(self) -> None:
        """Until a shard holds an episode, or the run stops. The size calls are waited on
        with a timeout: shards never placed (a ``run.shard_resource`` no node defines) never
        answer, and a plain ray.get there kept a stop from reaching the learner."""
        pending = None
        while True:
            if pending is None:
                pending = [s.size.remote() for s in self.shards]
            ready, _ = ray.wait(pending, num_returns=len(pending), timeout=1.0)
            if len(ready) == len(pending):
                sizes, pending = ray.get(pending), None
                if sum(s["episodes"] for s in sizes) > 0:
                    ray.get(self.coordinator.set_ready.remote())
                    return
            if ray.get(self.coordinator.status.remote())["stopped"]:
                return
            if pending is None:
                time.sleep(0.2)

    def publish(self) -> None:
        ref = ray.put(encode(self.agent.get_weights()))
        self.coordinator.publish.remote(self.agent.updates, [ref], self.epoch)

    def checkpoint(self) -> None:
        self.agent.save(self.ckpt_dir / CHECKPOINT)
        runlog.atomic_write_json(self.ckpt_dir / LEARNER_STATE,
                                 {"updates": self.agent.updates, "time": time.time()})

    def run(self) -> dict:
        run = self.cfg.run
        if self.agent.updates > 0:
            # a restored learner hands its weights out at once: the env actors wait for them
            # (and an empty replay fills with episodes of the learned policy, not at random)
            self.publish()
        self._wait_for_data()
        pending = None
        lags = collections.deque(maxlen=100)
        while True:
            t0 = time.perf_counter()
            granted = ray.get(self.coordinator.acquire_updates.remote(1, self.epoch))
            if granted <= 0:
                break
            batch = None
            while batch is None:
                if pending is None:
                    pending = self._request()
                batch = self._gather(pending)
                pending = self._request()  # the next batch is sampled while we train
                if batch is None:
                    # every shard empty (their directories lost): retried for ever, and a
                    # Ctrl-C never reached this loop
                    if ray.get(self.coordinator.status.remote())["stopped"]:
                        break
                    time.sleep(0.1)
            if batch is None:  # stopped: the grant is handed back, not counted as trained
                ray.get(self.coordinator.return_updates.remote(granted, self.epoch))
                break
            t1 = time.perf_counter()
            self.wait_s += t1 - t0
            metrics = self.agent.train_step(batch)
            self.train_s += time.perf_counter() - t1
            updates = self.agent.updates
            if "policy_version" in batch:
                lag = policy_lags(batch["policy_version"], updates)
                if len(lag):
                    lags.append(float(np.mean(lag)))
            if updates % run.broadcast_every == 0 or updates == 1:
                self.publish()
            if updates % run.checkpoint_every == 0:
                self.checkpoint()
            if updates % run.log_every == 0:
                for key, value in metrics.items():
                    self.writer.add_scalar(f"train/{key}", value, updates)
                info = self.info()
                if lags:
                    info["policy_lag"] = float(np.mean(lags))
                for key in ("wait_fraction", "updates_per_s", "policy_lag"):
                    if key in info:
                        self.writer.add_scalar(f"learner/{key}", info[key], updates)
                self.coordinator.report_learner.remote(info)
        self.checkpoint()
        self.publish()
        if self._writer is not None:
            self._writer.flush()
        return self.info()

    def info(self) -> dict:
        import torch

        total = self.wait_s + self.train_s
        return {"updates": self.agent.updates, "wait_s": self.wait_s, "train_s": self.train_s,
                "torch_threads": torch.get_num_threads(),
                "wait_fraction": self.wait_s / total if total else 0.0,
                # this process's updates over its time (a restored count is not of it)
                "updates_per_s": (self.agent.updates - self._updates0) / total if total else 0.0,
                "restored": self.restored,
                "node_id": ray.get_runtime_context().get_node_id()}
