"""The Ray-free training loop: envs, episode records, one replay shard and the agent in one process.

Pieces the Ray runtime reuses: :class:`Collector` (steps a batch of envs through one policy
call per step and builds episode records) and :func:`env_spec` (K, actions and image shape of
the configured env). :func:`train` is the whole loop: random-policy prefill of
``replay.prefill`` env steps, then one learner update per ``run.train_every`` env steps,
acting with the agent's current policy. :func:`evaluate` plays episodes with a policy and
scores them through :mod:`mtd.metrics`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from mtd import metrics
from mtd.config import Config
from mtd.envs import make_env
from mtd.records import EpisodeBuilder

__all__ = ["Collector", "Finished", "env_spec", "train", "evaluate", "TrainResult"]

PolicyFn = Callable[..., tuple]


def env_spec(cfg: Config) -> dict:
    """``num_tasks``, ``num_actions``, ``image_shape`` and ``task_names`` of the env."""
    env = make_env(cfg.env, seed=0)
    return {"num_tasks": int(env.num_tasks), "num_actions": int(env.action_space.n),
            "image_shape": tuple(env.observation_space["image"].shape),
            "task_names": tuple(env.task_names)}


@dataclass
class Finished:
    """A finished episode: its record and the env's last ``info`` (Crafter's counters)."""

    record: dict
    info: dict
    env_index: int = 0


class Collector:
    """Steps several envs in lockstep with one batched policy call per step.

    ``policy(obs, state, greedy=...) -> (actions, state)`` gets ``obs`` with ``image``
    (B, H, W, 3), ``task`` (B, K) and ``is_first`` (B,); ``None`` means uniform random actions.
    Finished episodes come back from :meth:`step` as :class:`Finished` items, tagged with
    :attr:`policy_version`; the env is reset at once and its next entry is ``is_first``.

    A policy's latent follows an episode from its ``is_first`` on: an env whose episode began
    before the policy took over (random prefill, an env actor's first weights) goes on at
    random until that episode ends, since the policy would start its latent from zeros in mid
    episode, where design section 7 resets it at ``is_first`` only (until the twenty-fourth
    session the policy took over such episodes so, once per run for each env).
    """

    def __init__(self, envs: list, seed: int = 0):
        self.envs = envs
        self.rng = np.random.default_rng(seed)
        self.num_actions = int(envs[0].action_space.n)
        self.policy_version = 0
        self.steps = 0
        self.state = None
        self._builders = [EpisodeBuilder() for _ in envs]
        self._obs = []
        for i, (env, builder) in enumerate(zip(envs, self._builders)):
            obs, info = env.reset()  # envs come seeded by their constructor
            builder.reset(obs, info)
            self._obs.append(obs)
        self._first = np.ones(len(envs), bool)
        self._followed = np.zeros(len(envs), bool)  # the policy saw this episode's is_first

    def batch(self) -> dict:
        return {"image": np.stack([o["image"] for o in self._obs]),
                "task": np.stack([o["task"] for o in self._obs]).astype(np.float32),
                "is_first": self._first.copy()}

    def step(self, policy: PolicyFn | None = None, greedy: bool = False) -> list[Finished]:
        if policy is None:
            actions = self.rng.integers(0, self.num_actions, len(self.envs))
            self.state = None  # a latent does not follow random actions
            self._followed[:] = False
        else:
            starts = self.state is None
            actions, self.state = policy(self.batch(), self.state, greedy=greedy)
            actions = np.asarray(actions)
            if actions.dtype.kind not in "iu":  # int() cut a policy's 2.9 to 2
                raise ValueError(f"the policy returned {actions.dtype} actions; actions are "
                                 f"integers in [0, {self.num_actions})")
            if self.state is None:  # a policy without a latent (scripted): nothing to follow
                self._followed[:] = True
            else:  # a latent that starts now (from zeros) follows the episodes starting now
                self._followed = self._first.copy() if starts else self._followed | self._first
                if not self._followed.all():  # episodes begun before the policy: at random
                    actions = np.where(self._followed, actions,
                                       self.rng.integers(0, self.num_actions, len(self.envs)))
        self._first[:] = False
        finished = []
        for i, (env, builder) in enumerate(zip(self.envs, self._builders)):
            action = int(actions[i])
            obs, _, terminated, truncated, info = env.step(action)
            builder.step(action, obs, info, terminated)
            if terminated or truncated:
                finished.append(Finished(builder.finish(self.policy_version), info, i))
                obs, reset_info = env.reset()
                builder.reset(obs, reset_info)
                self._first[i] = True
                self._followed[i] = False
            self._obs[i] = obs
        self.steps += len(self.envs)
        return finished


@dataclass
class TrainResult:
    env_steps: int = 0
    updates: int = 0
    episodes: list = field(default_factory=list)  # metrics.episode_summary dicts
    last_metrics: dict = field(default_factory=dict)
    seconds: float = 0.0

    def scores(self) -> dict:
        return metrics.scores(self.episodes)


def train_env_seeds(seed: int, envs: int) -> list[int]:
    """The env seeds :func:`train` gives its ``envs`` envs for ``seed``."""
    return [seed * 1000 + i for i in range(envs)]


def _make_agent(cfg: Config, spec: dict, seed: int):
    from mtd.model import Agent  # torch is imported only when training

    return Agent(cfg, spec["num_tasks"], spec["num_actions"], spec["image_shape"], seed=seed)


def train(cfg: Config, strategy, steps: int, seed: int = 0, agent=None,
          on_episode: Callable[[Finished, int], None] | None = None,
          on_update: Callable[[int, dict], None] | None = None) -> tuple:
    """Trains for ``steps`` aggregate env steps; returns ``(agent, TrainResult)``.

    ``strategy`` is a relabel strategy (name, ``+`` spec or frozenset). ``on_episode(finished,
    env_step)`` and ``on_update(updates, metrics)`` are optional hooks for logging.

    Steps are counted in whole batched steps (``run.envs_per_actor`` env steps each), so
    ``steps`` and ``replay.prefill`` round up to a multiple of it. After the prefill the
    loop keeps ``(env_steps - prefill) // train_every`` updates done; until the first
    episode has finished there is nothing to sample, and while no window of replay has a
    candidate task of ``strategy`` (e.g. ``fc`` before any task was completed) none can be
    drawn: the loop goes on collecting, and the updates owed by then run at once. (The Ray
    learner waits for a first episode too, but fails when no shard has a candidate window:
    its env actors are held to the train ratio and could not collect on, docs/runtime.md.)

    ``agent`` (default: a new one from ``seed``) may be one trained before: it goes on from its
    own counters, but the loop's replay is new, so the random prefill and the update
    schedule start again. Episodes are stamped with ``agent.updates`` when they finish, 0
    during the random prefill (the version of random actions, as the Ray runtime stamps it).
    """
    from mtd.replay import NoCandidateError, ReplayShard, training_strategy

    if steps <= 0:
        raise ValueError(f"steps must be positive, got {steps}")
    strategy = training_strategy(strategy)
    spec = env_spec(cfg)
    if agent is not None:  # an A=3 agent trained on a 5-action env without a word
        have = {"num_tasks": agent.num_tasks, "num_actions": agent.num_actions,
                "image_shape": tuple(agent.image_shape)}
        want = {k: tuple(v) if k == "image_shape" else v for k, v in spec.items() if k in have}
        if have != want:
            raise ValueError(f"agent was built for {have}, the config's env {cfg.env.kind!r} "
                             f"has {want}")
    agent = agent if agent is not None else _make_agent(cfg, spec, seed)
    shard = ReplayShard(cfg.replay.capacity, seed=seed, num_actions=spec["num_actions"],
                        num_tasks=spec["num_tasks"], image_shape=spec["image_shape"])
    envs = [make_env(cfg.env, seed=s) for s in train_env_seeds(seed, cfg.run.envs_per_actor)]
    collector = Collector(envs, seed=seed)
    result = TrainResult()
    t0 = time.perf_counter()
    prefill, every = cfg.replay.prefill, cfg.run.train_every
    while collector.steps < steps:
        acting = collector.steps >= prefill
        if acting:  # as get_weights() stamps weights; a resumed agent's from its first step
            collector.policy_version = agent.updates
        finished = collector.step(agent.policy if acting else None)
        for item in finished:
            shard.add(item.record)
            result.episodes.append(metrics.episode_summary(item.record))
            if on_episode:
                on_episode(item, collector.steps)
        if collector.steps >= prefill and shard.num_episodes:
            while result.updates < (collector.steps - prefill) // every:
                try:
                    batch = shard.sample(cfg.replay.batch, cfg.replay.length, strategy,
                                         prioritize_ends=cfg.replay.prioritize_ends)
                except NoCandidateError:  # collect on; the owed updates run later
                    break
                result.last_metrics = agent.train_step(batch)
                result.updates += 1
                if on_update:
                    on_update(result.updates, result.last_metrics)
    result.env_steps = collector.steps
    result.seconds = time.perf_counter() - t0
    return agent, result


def evaluate(cfg: Config, policy: PolicyFn | None, episodes: int, seed: int = 12345,
             greedy: bool = False, batch: int = 16) -> dict:
    """Plays ``episodes`` episodes (``policy=None``: random) and returns :func:`metrics.scores`.

    Envs run in batches of up to ``batch``; each env contributes exactly its first episode, so
    short (e.g. successful) episodes are not over-represented. ``seed`` fixes the worlds and
    the policy's sampling: a :class:`~mtd.model.Policy`'s generator, or an ``Agent.policy``'s
    acting generator, is seeded per batch as the evaluator actor does, and put back after (the
    same call twice scored differently until the twenty-fourth session, and advanced the
    agent's acting stream).
    """
    summaries = []
    generator = getattr(policy, "generator", None)
    if generator is None:  # Agent.policy, a bound method: the agent's acting generator
        generator = getattr(getattr(policy, "__self__", None), "act_generator", None)
    saved = generator.get_state() if generator is not None else None
    try:
        while len(summaries) < episodes:
            n = min(batch, episodes - len(summaries))
            base = seed + len(summaries)
            collector = Collector([make_env(cfg.env, seed=base + i) for i in range(n)],
                                  seed=base)
            if generator is not None:
                generator.manual_seed(base)
            done = [False] * n
            while not all(done):
                for item in collector.step(policy, greedy=greedy):
                    if not done[item.env_index]:
                        done[item.env_index] = True
                        summaries.append(metrics.episode_summary(item.record))
    finally:
        if saved is not None:
            generator.set_state(saved)
    return metrics.scores(summaries)
