"""The Ray-free loop's schedule (:func:`mtd.loop.train`) with a stub agent: prefill, update
count, episode stamps. The learning itself is tests/test_learning.py."""

import re

import numpy as np
import pytest

from mtd.config import load_config
from mtd.loop import train


class StubAgent:
    """Acts at random, counts updates; ``updates`` may start above 0 (an agent trained before).
    Built for the tiny preset's env (train() checks the sizes)."""

    num_tasks, num_actions, image_shape = 4, 5, (32, 32, 3)

    def __init__(self, updates: int = 0):
        self.updates = updates
        self.acted = 0  # env steps the policy chose
        self.rng = np.random.default_rng(0)

    def policy(self, obs, state, greedy=False):
        n = obs["image"].shape[0]
        self.acted += n
        return self.rng.integers(0, 5, n), state

    def train_step(self, batch):
        assert batch["image"].shape[:2] == (2, 4)
        self.updates += 1
        return {"model_loss": 1.0}


@pytest.mark.parametrize("prefill, every, steps, envs", [(40, 2, 200, 2), (41, 3, 150, 2),
                                                        (7, 5, 123, 4)])
def test_prefill_and_update_schedule(prefill, every, steps, envs):
    cfg = load_config("tiny", [f"replay.prefill={prefill}", f"run.train_every={every}",
                               f"run.envs_per_actor={envs}", "replay.batch=2",
                               "replay.length=4"])
    stub = StubAgent()
    _, result = train(cfg, "cpa", steps, seed=0, agent=stub)
    assert result.env_steps == -(-steps // envs) * envs  # whole batched steps
    assert result.env_steps - stub.acted == -(-prefill // envs) * envs  # random prefill
    assert result.updates == stub.updates == (result.env_steps - prefill) // every


def _stamps(cfg, steps: int, stub: StubAgent):
    """Trains ``stub`` for ``steps``; returns the result and the finished episodes' versions."""
    stamps = []
    _, result = train(cfg, "cpa", steps, seed=0, agent=stub,
                      on_episode=lambda item, step: stamps.append(
                          int(item.record["policy_version"])))
    return result, stamps


def test_episodes_are_stamped_with_the_agents_update_count():
    """As get_weights() stamps weights: an agent trained before goes on from its count."""
    cfg = load_config("tiny", ["replay.prefill=20", "run.train_every=2", "replay.batch=2",
                               "replay.length=4"])
    stub = StubAgent(updates=100)
    result, stamps = _stamps(cfg, 300, stub)
    assert stub.updates == 100 + result.updates and result.updates > 50
    assert stamps and stamps == sorted(stamps) and stamps[-1] > 100
    assert set(stamps) <= {0} | set(range(100, stub.updates + 1))


def test_a_resumed_agents_episodes_carry_its_count_before_its_first_new_update():
    """No prefill and updates owed only after 1000 steps: every episode is the agent's own,
    stamped 100 (it read 0, the random prefill's version, until the sixteenth session)."""
    cfg = load_config("tiny", ["replay.prefill=0", "run.train_every=1000", "replay.batch=2",
                               "replay.length=4"])
    stub = StubAgent(updates=100)
    result, stamps = _stamps(cfg, 200, stub)
    assert result.updates == 0 and stub.acted == result.env_steps
    assert stamps and set(stamps) == {100}


def test_updates_wait_for_a_window_with_a_candidate_task(monkeypatch):
    """Future Completed has no candidate until some task is completed: the loop collects on
    and runs the owed updates once one is (it raised NoCandidateError until the sixteenth
    session; the Ray learner waited)."""
    from mtd.replay import NoCandidateError, ReplayShard

    cfg = load_config("tiny", ["replay.prefill=8", "run.train_every=2", "run.envs_per_actor=2",
                               "replay.batch=2", "replay.length=4"])
    shard_sample = ReplayShard.sample
    refused = []

    def sample(self, *args, **kwargs):
        if len(refused) < 5:  # as a replay without a completed task answers
            refused.append(self.num_episodes)
            raise NoCandidateError("no candidate task at any window start")
        return shard_sample(self, *args, **kwargs)

    monkeypatch.setattr(ReplayShard, "sample", sample)
    stub = StubAgent()
    _, result = train(cfg, "fc", 200, seed=0, agent=stub)
    assert len(refused) == 5
    assert result.updates == stub.updates == (result.env_steps - 8) // 2  # all caught up


class _StubAgent:
    num_tasks, num_actions, image_shape = StubAgent.num_tasks, 5, StubAgent.image_shape

    def __init__(self):
        self.updates = 0
        self.rng = np.random.default_rng(0)

    def policy(self, obs, state, greedy=False):
        return self.rng.integers(0, 5, obs["image"].shape[0]), state

    def train_step(self, batch):
        self.updates += 1
        return {"model_loss": 1.0}


@pytest.mark.parametrize("attr,value", [("num_actions", 3), ("num_tasks", 5),
                                        ("image_shape", (64, 64, 3))])
def test_the_loop_refuses_an_agent_built_for_another_env(attr, value):
    """An agent of 3 actions trained on the 5-action env without a word (it never took actions
    3 and 4); other sizes failed inside the first policy call."""
    stub = StubAgent()
    setattr(stub, attr, value)
    with pytest.raises(ValueError, match=f"agent was built for .*'{attr}': "
                                         f"{re.escape(repr(value))}.*env 'tiny' has"):
        train(load_config("tiny"), "cpa", 50, seed=0, agent=stub)
    assert stub.acted == stub.updates == 0


def test_the_loop_samples_with_the_configured_strategy_capacity_and_weighting(monkeypatch):
    """LP3, LP4, LP7: train() hands the shard the run's strategy and replay.prioritize_ends,
    and builds it with replay.capacity."""
    import mtd.replay
    from mtd.config import load_config
    from mtd.loop import train
    from mtd.replay import parse_strategy

    seen = []

    class Spy(mtd.replay.ReplayShard):
        def sample(self, batch_size, length, strategy="nr", rng=None, prioritize_ends=False):
            seen.append((strategy, prioritize_ends, self.capacity_steps, self.num_steps))
            return super().sample(batch_size, length, strategy, rng, prioritize_ends)

    monkeypatch.setattr(mtd.replay, "ReplayShard", Spy)
    cfg = load_config("tiny", ["replay.prefill=20", "run.train_every=4", "replay.batch=2",
                               "replay.length=4", "replay.capacity=40",
                               "replay.prioritize_ends=true"])
    _, result = train(cfg, "aa", 160, seed=0, agent=_StubAgent())
    assert result.updates > 5 and len(seen) == result.updates
    assert all(s == parse_strategy("aa") for s, *_ in seen)
    assert all(p is True for _, p, _, _ in seen)
    assert all(cap == 40 and n <= 40 for _, _, cap, n in seen)


class _FakeEnv:
    """A one-task env whose episodes last ``length`` steps (truncated)."""

    def __init__(self, length: int):
        import gymnasium as gym

        self.length = length
        self.action_space = gym.spaces.Discrete(3)
        self.t = 0

    def _obs(self):
        return {"image": np.full((4, 4, 3), self.t, np.uint8), "task": np.ones(1, np.uint8)}

    def reset(self, seed=None, options=None):
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        info = {"task_rewards": np.zeros(1, np.float32), "task_completed": np.zeros(1, bool)}
        return self._obs(), 0.0, False, self.t >= self.length, info


def test_evaluate_takes_exactly_the_first_episode_of_each_env(monkeypatch):
    """LP5: evaluate's docstring: each env contributes exactly its first episode, so short
    episodes are not over-represented. Envs of episode lengths 1, 2, 3."""
    import mtd.loop
    from mtd.config import load_config

    monkeypatch.setattr(mtd.loop, "make_env", lambda env_cfg, seed: _FakeEnv(1 + seed % 3))
    lengths = []
    real = mtd.loop.metrics.episode_summary

    def summary(record):
        lengths.append(len(record["is_first"]))
        return real(record)

    monkeypatch.setattr(mtd.loop.metrics, "episode_summary", summary)
    scores = mtd.loop.evaluate(load_config("tiny"), None, episodes=3, seed=0, batch=3)
    assert scores["episodes"] == 3 and sorted(lengths) == [2, 3, 4]


def test_the_policy_sees_is_first_on_the_entry_after_a_reset():
    """LP6: after an env's episode ends and it is reset, the next policy call has
    is_first True for that env (the policy resets its latent, design 7), False otherwise."""
    from mtd.loop import Collector

    seen = []

    def policy(obs, state, greedy=False):
        seen.append(obs["is_first"].tolist())
        return np.zeros(len(obs["is_first"]), np.int64), state

    collector = Collector([_FakeEnv(2), _FakeEnv(3)], seed=0)
    finished = [[f.env_index for f in collector.step(policy)] for _ in range(6)]
    assert finished == [[], [0], [1], [0], [], [0, 1]]
    assert seen == [[True, True], [False, False], [True, False], [False, True],
                    [True, False], [False, False]]


def test_the_collector_refuses_a_policys_non_integer_actions_before_any_env_steps():
    """int() cut a policy's 2.9 to action 2, past the env's own refusal of non-integers."""
    from mtd.envs import TinyMultiTask
    from mtd.loop import Collector

    env = TinyMultiTask(seed=0)
    collector = Collector([env], seed=0)
    with pytest.raises(ValueError, match="the policy returned float64 actions; actions are "
                                         r"integers in \[0, 5\)"):
        collector.step(lambda obs, state, greedy=False: (np.array([2.9]), state))
    assert collector.steps == 0 and env._steps == 0
    collector.step(lambda obs, state, greedy=False: (np.array([2], np.int32), state))
    assert collector.steps == 1


def test_episodes_begun_before_a_stateful_policy_go_on_at_random_until_they_end():
    """The policy starts its latent from zeros when it takes over (after the random prefill,
    an env actor's first weights): in mid episode, against design section 7's reset at
    is_first only. Such an episode now goes on at random; the policy acts from each env's
    next is_first. A scripted policy without a latent acts at once."""
    from mtd.loop import Collector

    def stateful(obs, state, greedy=False):
        calls.append(obs["is_first"].tolist())
        return np.full(len(obs["is_first"]), 2, np.int64), {"n": len(calls)}

    calls = []
    collector = Collector([_FakeEnv(4), _FakeEnv(6)], seed=0)
    for _ in range(2):
        collector.step(None)  # prefill: both envs 2 steps into their episodes
    episodes = []
    for _ in range(10):
        episodes += [(f.env_index, f.record["action"][1:].tolist())
                     for f in collector.step(stateful)]
    assert calls[0] == [False, False] and len(calls) == 10
    first = {i: a for i, a in episodes[::-1]}  # each env's first finished episode
    assert first[0][2:] != [2, 2] and first[1][2:] != [2, 2, 2, 2]  # at random after the switch
    later = [a for i, a in episodes if a is not first[i]]
    assert later and all(a == [2] * len(a) for a in later)  # begun under the policy
    assert [i for i, _ in episodes] == [0, 1, 0, 0, 1]

    collector = Collector([_FakeEnv(4)], seed=0)
    collector.step(None)
    got = [f.record["action"][1:].tolist() for _ in range(3)
           for f in collector.step(lambda obs, state, greedy=False: (np.array([2]), None))]
    assert got == [[got[0][0], 2, 2, 2]]  # no latent: the scripted policy acts at once


def test_evaluate_seeds_the_policys_sampling_and_puts_its_generator_back():
    """evaluate's seed fixed the worlds only: the same call twice scored differently, and it
    advanced the agent's acting stream. A Policy copy of the weights scores the same."""
    import torch

    from mtd.loop import env_spec, evaluate
    from mtd.model import Agent, Policy

    torch.set_num_threads(1)
    cfg = load_config("tiny")
    spec = env_spec(cfg)
    agent = Agent(cfg, spec["num_tasks"], spec["num_actions"], spec["image_shape"], seed=0)
    before = agent.act_generator.get_state()
    runs = [evaluate(cfg, agent.policy, 12, seed=5, batch=6) for _ in range(2)]
    assert torch.equal(agent.act_generator.get_state(), before)
    copy = Policy(cfg, spec["num_tasks"], spec["num_actions"], spec["image_shape"], seed=9)
    copy.set_weights(agent.get_weights())
    runs.append(evaluate(cfg, copy, 12, seed=5, batch=6))
    for run in runs[1:]:
        np.testing.assert_array_equal(run["assigned_rates"], runs[0]["assigned_rates"])
        np.testing.assert_array_equal(run["overall_rates"], runs[0]["overall_rates"])
