"""The tiny multi-task grid world keeps Multi-Task Crafter's interface and rules."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from mtd.config import load_config
from mtd.envs import TinyMultiTask, make_env
from mtd.envs.assignment import TaskAssignment
from mtd.loop import Collector, evaluate
from mtd.records import validate

LEFT, RIGHT, UP, DOWN = 1, 2, 3, 4


def test_check_env():
    check_env(TinyMultiTask(), skip_render_check=True)


@pytest.mark.parametrize("kwargs, match", [
    ({"num_task": 2}, "unexpected keyword argument 'num_task'"),
    ({"length": 0}, r"length must be an integer >= 1 \(steps\), got 0"),
    ({"grid": 2, "num_tasks": 8}, r"grid must be an integer >= 3 \(cells\), got 2"),
    ({"num_tasks": 9}, r"num_tasks must be an integer in \[1, 8\], got 9"),
    ({"num_tasks": 0}, r"num_tasks must be an integer in \[1, 8\]"),
    # int() would cut these silently (length 2.7 ran 2 steps, True made one task)
    ({"length": 2.7}, r"length must be an integer >= 1 \(steps\), got 2.7 \(float\)"),
    ({"length": 2.0}, r"length must be an integer >= 1 \(steps\), got 2.0 \(float\)"),
    ({"grid": 3.9}, r"grid must be an integer >= 3 \(cells\), got 3.9"),
    ({"num_tasks": True}, r"num_tasks must be an integer in \[1, 8\], got True \(bool\)"),
    ({"length": "10"}, r"length must be an integer >= 1 \(steps\), got '10' \(str\)"),
    ({"grid": 5, "size": (16, 16)}, "too small for a 5-cell room"),
    ({"size": (32, 32, 3)}, r"size must be \(width, height\) in pixels"),
    # tuple() and int() took these: 64.9 was cut to 64, strings passed, a bool was 1 pixel
    ({"size": (64.9, 64)}, r"size must be \(width, height\) in pixels, two integers >= 1"),
    ({"size": ("64", "64")}, r"size must be \(width, height\) in pixels"),
    ({"size": 64}, r"size must be \(width, height\) in pixels, two integers >= 1, got 64"),
    ({"size": (True, 64)}, r"size must be \(width, height\) in pixels"),
    ({"seed": -1}, r"seed must be None or an integer >= 0, got -1"),
    ({"seed": 1.5}, r"seed must be None or an integer >= 0, got 1.5"),
    ({"render_mode": "human"}, "render_mode"),
])
def test_bad_constructor_args(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        TinyMultiTask(**kwargs)


def test_numpy_integer_seeds_and_sizes_and_a_refused_reset_seed():
    def tasks(env, n=12):  # the first tasks of a few episodes: they follow the seed
        out = []
        for _ in range(n):
            out.append(int(env.reset()[1]["assigned"]))
        return out

    want = tasks(TinyMultiTask(seed=3, size=(40, 40)))
    assert len(set(want)) > 1 and want != tasks(TinyMultiTask(seed=4, size=(40, 40)))
    assert tasks(TinyMultiTask(seed=np.int64(3), size=(np.int64(40), 40))) == want
    env = TinyMultiTask(seed=3, size=(40, 40))
    with pytest.raises(ValueError, match="seed must be None or an integer >= 0"):
        env.reset(seed="3")
    assert tasks(env) == want  # the refused seed left the constructor's standing


def test_size_is_width_height_as_in_crafter():
    """env.size means one thing for both env kinds: (width, height), images (H, W, 3)."""
    env = TinyMultiTask(size=(48, 32))
    obs, _ = env.reset(seed=0)
    assert obs["image"].shape == env.observation_space["image"].shape == (32, 48, 3)
    assert env.observation_space.contains(obs)


def test_bad_actions_are_refused_before_the_agent_moves():
    env = TinyMultiTask(length=10)
    obs, _ = env.reset(seed=0)
    for bad in (-1, 5, 1.0):
        with pytest.raises(ValueError, match=r"action must be an integer in \[0, 5\)"):
            env.step(bad)
    assert env._steps == 0 and np.array_equal(env.step(0)[0]["image"], obs["image"])


def test_a_reset_seed_overrides_the_constructor_seed():
    a, b = TinyMultiTask(seed=4), TinyMultiTask()
    a.reset(seed=7), b.reset(seed=7)
    assert [a.reset()[1]["assigned"] for _ in range(20)] == [b.reset()[1]["assigned"]
                                                            for _ in range(20)]


def test_touching_objects_completes_tasks_and_reassigns():
    env = TinyMultiTask(num_tasks=4, grid=5, length=50, assignment=np.eye(4)[0])
    obs, info = env.reset(seed=0)
    assert info["assigned"] == 0 and obs["task"].tolist() == [1, 0, 0, 0]
    # object 0 is the top-left corner: two ups and two lefts from the centre
    for a in (UP, UP, LEFT):
        obs, r, term, trunc, info = env.step(a)
        assert r == 0 and not info["task_completed"].any()
    obs, r, term, trunc, info = env.step(LEFT)
    assert r == 1.0 and info["task_completed"].tolist() == [True, False, False, False]
    assert info["assigned"] == 0 and info["task_rewards"].tolist() == [1, 0, 0, 0]
    new = int(np.argmax(obs["task"]))
    assert new != 0
    # walk to the top-right corner (object 1): completes task 1, on or off assignment
    for _ in range(4):
        obs, r, term, trunc, info = env.step(RIGHT)
    assert info["task_completed"][1] and r == (1.0 if new == 1 else 0.0)
    assert env.completed.tolist() == [True, True, False, False]


def test_all_done_terminates_and_length_truncates():
    env = TinyMultiTask(num_tasks=2, grid=3, length=100)
    env.reset(seed=1)
    seq = [UP, LEFT, RIGHT, RIGHT]  # (0,0) then (0,2)
    for a in seq:
        obs, r, term, trunc, info = env.step(a)
    assert term and not trunc
    env = TinyMultiTask(length=3)
    env.reset(seed=0)
    out = [env.step(0)[3] for _ in range(3)]
    assert out == [False, False, True]


def test_make_env_and_collector_records():
    cfg = load_config("test", ["env.kind=tiny", "env.length=24"])
    env = make_env(cfg.env, seed=0)
    assert isinstance(env, TinyMultiTask) and env.num_tasks == cfg.env.tiny_tasks
    col = Collector([make_env(cfg.env, seed=i) for i in range(3)], seed=0)
    col.policy_version = 7
    finished = []
    while len(finished) < 6:
        finished += col.step()
    for item in finished:
        assert validate(item.record) == 4
        assert int(item.record["policy_version"]) == 7
        assert len(item.record["action"]) <= 25
    assert col.steps % 3 == 0


def test_random_policy_succeeds_sometimes_but_far_from_always():
    cfg = load_config("test", ["env.kind=tiny", "env.length=24"])
    result = evaluate(cfg, None, episodes=200, seed=0)
    mean_assigned = float(np.mean(result["assigned_rates"]))
    assert 5 < mean_assigned < 40
    assert result["episodes"] == 200


def test_greedy_oracle_policy_solves_it():
    """A policy that reads the task one-hot walks straight to the object: near 100 %."""
    env = TinyMultiTask()
    targets = env._objects

    def oracle(obs, state, greedy=False):
        acts = []
        for img, task in zip(obs["image"], obs["task"]):
            cell = 64 // 5
            rows, cols = np.nonzero(img[..., 0] == 255)  # the agent's white square
            pos = np.array([rows.min() // cell, cols.min() // cell])
            d = targets[int(np.argmax(task))] - pos
            acts.append(DOWN if d[0] > 0 else UP if d[0] < 0 else RIGHT if d[1] > 0 else LEFT)
        return np.array(acts), state

    cfg = load_config("test", ["env.kind=tiny", "env.length=24"])
    result = evaluate(cfg, oracle, episodes=20, seed=0)
    assert np.all(result["assigned_rates"] == 100.0)


def test_reset_forgets_the_previous_episodes_completions():
    rng = np.random.default_rng(0)
    ta = TaskAssignment(3)
    ta.reset(rng)
    ta.update(np.array([True, True, True]), rng)
    assert ta.all_done
    ta.reset(rng)
    assert not ta.all_done and ta.completed.tolist() == [False, False, False]
    now, _ = ta.update(np.array([True, False, False]), rng)
    assert now.tolist() == [True, False, False]  # task 0 completes again in the new episode


def test_a_task_completed_in_one_episode_completes_again_in_the_next():
    env = TinyMultiTask(num_tasks=4, grid=5, length=50, assignment=np.eye(4)[0])
    for _ in range(2):  # object 0 is the top-left corner: up, up, left, left from the centre
        env.reset(seed=0)
        for a in (3, 3, 1, 1):
            obs, r, term, trunc, info = env.step(a)
        assert info["task_completed"].tolist() == [True, False, False, False]
        assert r == 1.0 and int(np.argmax(obs["task"])) != 0  # and it reassigns


def test_tiny_every_episode_gets_the_full_time_limit():
    """T1: reset zeroes the step counter."""
    env = TinyMultiTask(length=3)
    for _ in range(2):
        env.reset(seed=0)
        assert [env.step(0)[3] for _ in range(3)] == [False, False, True]


def test_tiny_completing_every_task_on_the_last_step_terminates_without_truncation():
    """T2: the last open task completed exactly at the time limit: terminated, not truncated."""
    env = TinyMultiTask(num_tasks=2, grid=3, length=4)
    env.reset(seed=1)
    for a in (UP, LEFT, RIGHT, RIGHT):  # (0,0) then (0,2); the 4th step reaches the limit
        obs, r, term, trunc, info = env.step(a)
    assert term and not trunc


def test_tiny_touched_object_disappears_and_pays_only_once():
    """T3 (the object disappears), T5 (reward 1.0 at the completion only: standing on the
    cell again pays nothing)."""
    env = TinyMultiTask(num_tasks=4, grid=5, length=50, assignment=np.eye(4)[0])
    env.reset(seed=0)
    for a in (UP, UP, LEFT, LEFT):
        obs, r, term, trunc, info = env.step(a)
    assert r == 1.0 and info["task_completed"][0]
    obs, r, term, trunc, info = env.step(UP)  # against the wall: stays on object 0's cell
    assert r == 0.0 and not info["task_rewards"].any() and not info["task_completed"].any()
    obs, *_ = env.step(RIGHT)  # off the cell: it shows the background, no object colour
    c = 64 // 5
    assert (obs["image"][:c, :c] == 30).all()


def test_tiny_agent_stays_inside_the_room():
    """T4: moves are clipped to the grid x grid room."""
    env = TinyMultiTask(num_tasks=1, grid=5)
    env.reset(seed=0)
    for _ in range(4):  # from the centre (2, 2): two steps reach the bottom wall
        obs, *_ = env.step(DOWN)
    for _ in range(4):
        obs, *_ = env.step(RIGHT)
    c = 64 // 5
    rows, cols = np.nonzero((obs["image"] == 255).all(-1))
    assert (rows.min() // c, cols.min() // c) == (4, 4)
    assert rows.min() == 4 * c + 2 and cols.min() == 4 * c + 2  # the whole square is drawn
