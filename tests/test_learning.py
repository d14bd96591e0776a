"""Learning proof: MT-Dreamer learns the tiny multi-task world in a few CPU minutes.

The Ray-free loop (:func:`mtd.loop.train`) with ``configs/tiny.yaml`` (``configs/test.yaml``'s
sizes, one convolution layer fewer each way for 32 x 32 images, on
:class:`mtd.envs.TinyMultiTask`: 4 "touch object j" tasks in a 3 x 3 room, 10-step
episodes), fixed seed. The trained policy's assigned-task success (mean over tasks of the
Assigned rates of :mod:`mtd.metrics`) must be at least twice a random policy's and at least
30 points above it, both measured here on the same evaluation episodes.

In this room a task-blind fixed path (up, left, right, right, down, down, left, left) touches
all four corner objects in 8 of the 10 steps and scores 100 % on that metric, since a task is
only reassigned once completed. So the test also shows that the policy acts on its task
input: fed the one-hot of another task (rotated by one), the trained policy must do at least
30 points worse (measured 2026-12-15 09:33: 82.4 % with the true label, 11.0 % rotated,
random 30.0 %; docs/model.md).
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

    def wrong_task(obs, state, **kw):  # the same envs, the policy told another task
        return agent.policy({**obs, "task": np.roll(obs["task"], 1, -1)}, state, **kw)

    blind = float(np.mean(evaluate(cfg, wrong_task, episodes=300, seed=999)["assigned_rates"]))
    assert blind <= t - 30, (blind, t)
    assert trained["assigned_score"] > random["assigned_score"]
