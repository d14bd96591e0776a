"""Learning proof: MT-Dreamer learns the tiny multi-task world in a few CPU minutes.

The Ray-free loop (:func:`mtd.loop.train`) with ``configs/tiny.yaml`` (``configs/test.yaml``'s
model on :class:`mtd.envs.TinyMultiTask`: 4 "touch object j" tasks in a 3 x 3 room, 10-step
episodes), fixed seed. The trained policy's assigned-task success (mean over tasks of the
Assigned rates of :mod:`mtd.metrics`) must be at least twice a random policy's and at least
30 points above it, both measured here on the same evaluation episodes.
"""

import numpy as np
import pytest

from mtd.config import load_config
from mtd.loop import evaluate, train

STEPS = 4500  # 500 random prefill steps, then 2000 updates


@pytest.mark.timeout(900)
def test_mt_dreamer_learns_the_tiny_world(one_thread):
    cfg = load_config("tiny")
    random = evaluate(cfg, None, episodes=300, seed=999)
    agent, result = train(cfg, "cpa", STEPS, seed=0)
    trained = evaluate(cfg, agent.policy, episodes=300, seed=999)
    r = float(np.mean(random["assigned_rates"]))
    t = float(np.mean(trained["assigned_rates"]))
    assert result.updates == (STEPS - cfg.replay.prefill) // cfg.run.train_every
    assert 10 < r < 40  # the random policy succeeds sometimes, far from always
    assert t >= 2 * r and t >= r + 30, (t, r)
    assert result.last_metrics["task_accuracy"] > 0.9  # the latent carries the task
    assert trained["assigned_score"] > random["assigned_score"]
