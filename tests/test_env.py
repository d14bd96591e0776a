"""Multi-Task Crafter obeys design section 3, checked against Crafter's own counters."""

import crafter
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import mtd  # noqa: F401  (registers mtd/MultiTaskCrafter-v0)
from mtd.envs import MultiTaskCrafter, worldgen
from mtd.envs.crafter_env import MIN_SIZE, make_deterministic
from mtd.tasks import NUM_TASKS, TASK_INDEX, TASKS


def play(env, seed, steps=None, rng_seed=0):
    """Random play of one episode; yields (obs, reward, terminated, truncated, info, action)."""
    rng = np.random.default_rng(rng_seed)
    obs, info = env.reset(seed=seed)
    yield obs, 0.0, False, False, info, None
    t = 0
    while True:
        action = int(rng.integers(env.action_space.n))
        obs, reward, terminated, truncated, info = env.step(action)
        t += 1
        yield obs, reward, terminated, truncated, info, action
        if terminated or truncated or (steps and t >= steps):
            return


def test_tasks_are_crafters_achievements_in_order():
    env = crafter.Env()
    env.reset()
    _, _, _, info = env.step(0)
    assert tuple(info["achievements"]) == TASKS
    assert len(TASKS) == 22 == NUM_TASKS


def test_registered_on_import():
    env = gym.make("mtd/MultiTaskCrafter-v0", length=50)
    obs, _ = env.reset(seed=3)
    assert obs["image"].shape == (64, 64, 3) and obs["task"].shape == (22,)
    env.close()


def test_check_env_passes():
    check_env(MultiTaskCrafter(length=100), skip_render_check=True)


def test_spaces_and_reset_info():
    env = MultiTaskCrafter()
    assert env.action_space.n == 17 and len(env.action_names) == 17
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert obs["task"].dtype == np.uint8 and obs["task"].sum() == 1
    assert int(np.argmax(obs["task"])) == info["assigned"] == env.assigned


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_semantics_against_plain_crafter(seed):
    """Same world and actions as plain crafter.Env: same images; rewards, completions,
    reassignment and termination follow design section 3."""
    env = MultiTaskCrafter()
    gen = play(env, seed, rng_seed=seed)
    obs, _, _, _, info, _ = next(gen)
    # the world seed the wrapper drew for this episode, in a plain Crafter made deterministic
    plain = make_deterministic(crafter.Env(seed=env._env._seed))
    assert np.array_equal(plain.reset(), obs["image"])
    completed = np.zeros(NUM_TASKS, bool)
    assigned = info["assigned"]
    health = 9
    for obs, reward, terminated, truncated, info, action in gen:
        pimage, preward, pdone, pinfo = plain.step(action)
        assert np.array_equal(pimage, obs["image"])
        assert info["achievements"] == pinfo["achievements"]
        counts = np.array([pinfo["achievements"][n] for n in TASKS])
        now = (counts > 0) & ~completed
        assert np.array_equal(info["task_completed"], now)
        # reward vector: health shaping on open tasks, +1 on completion, 0 on completed tasks
        new_health = pinfo["inventory"]["health"]
        expect = np.where(completed, 0.0, 0.1 * (new_health - health)) + now
        np.testing.assert_allclose(info["task_rewards"], expect, atol=1e-6)
        assert info["task_rewards"].dtype == np.float32
        # crafter's scalar reward = the shaping plus 1 if anything unlocked
        np.testing.assert_allclose(preward, 0.1 * (new_health - health) + float(now.any()),
                                   atol=1e-6)
        assert info["assigned"] == assigned
        assert reward == pytest.approx(float(info["task_rewards"][assigned]))
        health = new_health
        completed |= now
        new_assigned = int(np.argmax(obs["task"]))
        if now[assigned] and not completed.all():
            assert not completed[new_assigned]  # reassigned to an open task
        else:
            assert new_assigned == assigned  # off-assignment completions keep the assignment
        assigned = new_assigned
        assert info["discount"] == (0.0 if new_health <= 0 else 1.0)
        assert terminated == bool(new_health <= 0 or completed.all())
        assert not truncated
    assert terminated and pdone  # random play dies well before 10000 steps


def test_reassignment_on_completing_the_assigned_task():
    """wake_up (task 21) assigned first and completed by sleeping: the next task is open."""
    hits = 0
    for seed in range(6):
        env = MultiTaskCrafter(seed=seed, assignment=np.eye(22)[21])
        obs, info = env.reset()
        assert info["assigned"] == 21
        done = False
        while not done:
            obs, r, term, trunc, info = env.step(env.action_names.index("sleep"))
            done = term or trunc
            if info["task_completed"][21]:
                hits += 1
                assert r > 0.5 and info["assigned"] == 21
                assert np.argmax(obs["task"]) != 21 and not env.completed[np.argmax(obs["task"])]
                break
    assert hits >= 1


def test_truncation_at_length():
    env = MultiTaskCrafter(length=20)
    obs, _ = env.reset(seed=5)
    noop = env.action_names.index("noop")
    for t in range(1, 21):
        obs, r, term, trunc, info = env.step(noop)
        assert not term
        assert trunc == (t == 20)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(noop)


def test_all_tasks_completed_terminates():
    env = MultiTaskCrafter(length=50)
    env.reset(seed=0)
    env._tasks.completed[:] = True
    env._tasks.completed[21] = False
    env._tasks.assigned = 21
    done = False
    while not done:
        obs, r, term, trunc, info = env.step(env.action_names.index("sleep"))
        done = term or trunc
    if info["task_completed"][21]:  # woke up within the limit: all tasks done
        assert term and not trunc and info["discount"] == 1.0
        assert np.argmax(obs["task"]) == 21  # nothing left to assign
    else:
        assert trunc


def test_several_completions_in_one_step_with_the_assigned_task_among_them():
    """Each completed task gets its +1 that step; the scalar reward is the assigned task's;
    the new assignment is drawn among the tasks still open after the step."""
    from mtd.tasks import TASK_INDEX

    coal = TASK_INDEX["collect_coal"]
    env = MultiTaskCrafter(area=(16, 16), assignment=np.eye(NUM_TASKS)[coal])
    env.reset(seed=1)
    done = [TASK_INDEX[n] for n in ("collect_coal", "collect_diamond", "eat_cow")]
    for j in done:
        env._env._player.achievements[TASKS[j]] = 1  # unlocked by this step
    obs, r, term, trunc, info = env.step(env.action_names.index("noop"))
    assert sorted(np.flatnonzero(info["task_completed"])) == sorted(done)
    assert info["assigned"] == coal and r == info["task_rewards"][coal]
    assert r >= 0.9 and all(info["task_rewards"][j] >= 0.9 for j in done)
    new = int(np.argmax(obs["task"]))
    assert new not in done and not env.completed[new] and not (term or trunc)


def test_the_assigned_task_completing_on_the_last_step_truncates_with_its_reward():
    env = MultiTaskCrafter(area=(16, 16), length=3, assignment=np.eye(NUM_TASKS)[5])
    env.reset(seed=2)
    noop = env.action_names.index("noop")
    env.step(noop), env.step(noop)
    env._env._player.achievements[TASKS[5]] = 1
    obs, r, term, trunc, info = env.step(noop)
    assert trunc and not term and info["assigned"] == 5 and info["task_completed"][5]
    assert r >= 0.9 and np.argmax(obs["task"]) != 5  # the observation shows the next task


def test_determinism_same_seed_same_rollout():
    def rollout(env, seed):
        return [(o["image"].copy(), o["task"].copy(), r, te, tr)
                for o, r, te, tr, _, _ in play(env, seed, steps=150, rng_seed=7)]

    a = rollout(MultiTaskCrafter(), 11)
    env = MultiTaskCrafter()
    rollout(env, 99)  # an earlier episode must not change a seeded one
    b = rollout(env, 11)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert np.array_equal(x[0], y[0]) and np.array_equal(x[1], y[1]) and x[2:] == y[2:]
    c = rollout(MultiTaskCrafter(), 12)
    assert not all(np.array_equal(x[0], y[0]) for x, y in zip(a, c))


def test_constructor_seed_and_unseeded_resets_continue_deterministically():
    e1, e2 = MultiTaskCrafter(seed=4), MultiTaskCrafter(seed=4)
    for _ in range(3):
        o1, i1 = e1.reset()
        o2, i2 = e2.reset()
        assert np.array_equal(o1["image"], o2["image"]) and i1["assigned"] == i2["assigned"]


def test_a_reset_seed_overrides_the_constructor_seed_for_good():
    """reset(seed=7) on an env built with seed=4 gives seed 7's stream from then on; the
    constructor's seed is not applied at a later unseeded reset (it used to be)."""
    worlds = []
    for env in (MultiTaskCrafter(seed=4, area=(16, 16)), MultiTaskCrafter(area=(16, 16))):
        env.reset(seed=7)
        worlds.append([env.reset()[0]["image"] for _ in range(2)])
    assert all(np.array_equal(a, b) for a, b in zip(*worlds))
    first_of_4 = MultiTaskCrafter(seed=4, area=(16, 16)).reset()[0]["image"]
    assert not np.array_equal(worlds[0][0], first_of_4)


def test_non_square_images_match_the_observation_space():
    env = MultiTaskCrafter(area=(16, 16), size=(64, 48))
    obs, _ = env.reset(seed=0)
    assert env.observation_space["image"].shape == obs["image"].shape == (48, 64, 3)
    assert env.observation_space.contains(obs)
    assert env.observation_space.contains(env.step(0)[0])


def test_the_smallest_image_crafter_can_draw_works_and_smaller_ones_are_refused():
    env = MultiTaskCrafter(area=(16, 16), size=(MIN_SIZE, MIN_SIZE + 9))
    obs, _ = env.reset(seed=0)
    assert obs["image"].shape == (MIN_SIZE + 9, MIN_SIZE, 3) and obs["image"].any()
    for bad in ((MIN_SIZE - 1, 64), (64, 8), (64,), (64, 64, 3), (64.5, 64), "ab", 64):
        with pytest.raises(ValueError, match=rf"size must be \(width, height\) in pixels, two "
                                             rf"integers >= {MIN_SIZE}, got"):
            MultiTaskCrafter(size=bad)
    for bad in ((0, 16), (16, -1), (16,)):
        with pytest.raises(ValueError, match=r"area must be \(width, height\) in cells, two "
                                             r"integers >= 1, got"):
            MultiTaskCrafter(area=bad)


@pytest.mark.parametrize("bad", [-1, 17, 2.9, "noop", None])
def test_out_of_range_actions_are_refused_before_the_world_moves(bad):
    env = MultiTaskCrafter(area=(16, 16))
    env.reset(seed=0)
    env.step(0)
    with pytest.raises(ValueError, match=r"action must be an integer in \[0, 17\)"):
        env.step(bad)
    assert env._env._step == env._steps == 1  # neither counter moved
    env.step(np.int64(16))  # numpy integers are actions
    assert env._steps == 2


def test_first_assignment_uniform_and_custom_distribution():
    env = MultiTaskCrafter(area=(16, 16))
    firsts = [env.reset(seed=s)[1]["assigned"] for s in range(660)]
    counts = np.bincount(firsts, minlength=22)
    assert counts.min() > 10 and counts.max() < 60  # ~30 each
    p = np.zeros(22)
    p[[2, 5]] = 1
    env = MultiTaskCrafter(area=(16, 16), assignment=p)
    assert {env.reset(seed=s)[1]["assigned"] for s in range(40)} == {2, 5}


@pytest.mark.parametrize("bad", [[1.0] * 21, [-1.0] + [1.0] * 21, [0.0] * 22, [np.nan] * 22,
                                 "uniform", {1: 2}, [1e308] * 22])  # NumPy's errors; an inf sum
def test_bad_assignment_distribution(bad):
    with pytest.raises(ValueError, match="assignment must be 22"):
        MultiTaskCrafter(area=(8, 8), assignment=bad)


def test_render_is_the_observation_and_leaves_the_game_alone():
    """Crafter's render() draws its night noise from the world's random stream: an env
    rendered at every step (a video wrapper) played another episode from the night on (step
    149 here) and its frames were not the observations."""
    plain = MultiTaskCrafter(area=(32, 32), seed=1)
    shown = MultiTaskCrafter(area=(32, 32), seed=1, render_mode="rgb_array")
    with pytest.raises(RuntimeError, match=r"render\(\) called before reset\(\)"):
        shown.render()
    a, _ = plain.reset()
    b, _ = shown.reset()
    actions = np.random.default_rng(0).integers(0, 17, 300)
    for t, action in enumerate(actions):
        frame = shown.render()
        assert np.array_equal(frame, b["image"]), t
        frame[:] = 0  # a copy
        assert np.array_equal(a["image"], b["image"]) and np.array_equal(a["task"], b["task"]), t
        a, _, done_a, cut_a, _ = plain.step(action)
        b, _, done_b, cut_b, _ = shown.step(action)
        if done_a or cut_a:
            assert (done_a, cut_a) == (done_b, cut_b)
            break
    assert t >= 200, t  # nights start at step ~150 of Crafter's 300-step day
    assert MultiTaskCrafter(area=(8, 8)).render() is None  # no render_mode


def test_crafter_envs_refuse_to_be_copied_and_check_fast_worldgen():
    import copy
    import pickle

    env = MultiTaskCrafter(area=(8, 8), seed=0)
    with pytest.raises(TypeError, match="cannot be copied"):  # the copy reset our world
        copy.deepcopy(env)
    with pytest.raises(TypeError, match="cannot be pickled"):
        pickle.dumps(env)
    for bad in ("no", "False", 0, None):  # bool("no") turned the compiled generator on
        with pytest.raises(ValueError, match="fast_worldgen must be True or False"):
            MultiTaskCrafter(area=(8, 8), fast_worldgen=bad)
    assert MultiTaskCrafter(area=(8, 8), fast_worldgen=np.bool_(False)).fast_worldgen is False


def test_step_before_reset_says_so():
    from mtd.envs import TinyMultiTask

    for env in (MultiTaskCrafter(area=(8, 8)), TinyMultiTask()):
        with pytest.raises(RuntimeError, match=r"step\(\) called before reset\(\)"):
            env.step(0)
        env.reset(seed=0)
        env.step(0)  # and after a reset it steps


def test_bad_constructor_args():
    with pytest.raises(ValueError, match=r"length must be an integer >= 1 \(steps\), got 0"):
        MultiTaskCrafter(length=0)
    for bad in (2.5, 3.0, True, "100"):  # int() would take these (2.5 as 2 steps)
        with pytest.raises(ValueError, match=r"length must be an integer >= 1 \(steps\), got "):
            MultiTaskCrafter(length=bad)
    assert MultiTaskCrafter(length=np.int64(5))._length == 5  # NumPy integers are integers
    with pytest.raises(ValueError, match="render_mode"):
        MultiTaskCrafter(render_mode="human")
    for bad in (float("nan"), float("inf"), "x", "0.5", None, True, 10**400):  # bool as 1.0
        with pytest.raises(ValueError, match="health_reward must be a finite number"):
            MultiTaskCrafter(health_reward=bad)
    for bad in ((64.9, 64), ("64", "64"), 64, (True, 64), "64x64"):  # 64.9 was cut to 64
        with pytest.raises(ValueError, match=r"size must be \(width, height\) in pixels, two "):
            MultiTaskCrafter(size=bad)
    assert MultiTaskCrafter(size=(np.int64(32), 24)).observation_space["image"].shape == (
        24, 32, 3)


def test_bad_seeds_are_refused_at_construction_and_reset_and_numpy_ints_are_seeds():
    """A bad constructor seed passed until gymnasium raised its own error at the first reset,
    after the seed had been dropped, so a second reset ran unseeded; np.int64 was refused."""
    for bad in (-1, 1.5, "7", True):
        with pytest.raises(ValueError, match="seed must be None or an integer >= 0, got "):
            MultiTaskCrafter(seed=bad)
        env = MultiTaskCrafter(area=(16, 16), seed=3)
        with pytest.raises(ValueError, match="seed must be None or an integer >= 0"):
            env.reset(seed=bad)
        assert env.reset()[1]["assigned"] == MultiTaskCrafter(area=(16, 16), seed=3).reset()[1][
            "assigned"]  # the constructor's seed still stands for the first reset
    a = MultiTaskCrafter(area=(16, 16), seed=np.int64(3)).reset()[0]["image"]
    assert np.array_equal(a, MultiTaskCrafter(area=(16, 16), seed=3).reset()[0]["image"])


def test_death_on_the_last_step_terminates_and_a_task_completed_then_ends_positive():
    """Design 3: death terminates (discount 0), also on the time limit's step, never with
    truncated; the open tasks end on the health loss, a task completed on that step on +1 plus
    it, which is still positive."""
    env = MultiTaskCrafter(area=(16, 16), length=3)
    env.reset(seed=2)
    noop = env.action_names.index("noop")
    env.step(noop), env.step(noop)
    assigned = env._tasks.assigned
    env._env._player.inventory["health"] = 0  # dies on the next step, the last one
    env._env._player.achievements[TASKS[assigned]] = 1  # and completes its task on it
    obs, r, term, trunc, info = env.step(noop)
    assert term and not trunc and info["discount"] == 0.0
    assert info["task_completed"][assigned] and r == info["task_rewards"][assigned] > 0
    others = [j for j in range(NUM_TASKS) if j != assigned]
    assert not env.completed[others].any() and np.all(info["task_rewards"][others] < 0)


def test_health_reward_scales_shaping():
    env = MultiTaskCrafter(health_reward=0.5)
    health = 9
    for obs, r, te, tr, info, a in play(env, 1, rng_seed=1):
        if a is None:
            continue
        h = info["inventory"]["health"]
        open_not_now = ~env.completed
        if open_not_now.any():
            j = int(np.flatnonzero(open_not_now)[0])
            assert info["task_rewards"][j] == pytest.approx(0.5 * (h - health))
        health = h


def test_death_ends_on_negative_reward_for_open_tasks():
    env = MultiTaskCrafter()
    for seed in range(3):
        for obs, r, term, trunc, info, a in play(env, seed, rng_seed=seed):
            pass
        assert term and info["discount"] == 0.0
        open_tasks = ~env.completed
        assert np.all(info["task_rewards"][open_tasks] < 0)


def test_long_rollouts_are_deterministic_across_instances():
    """Crafter's set-ordered chunks made rollouts drift; the wrapper fixes that."""
    def images(seed):
        env = MultiTaskCrafter()
        junk = [object() for _ in range(seed % 7)]  # shift memory addresses between runs
        out = [o["image"] for o, *_ in play(env, 3, steps=400, rng_seed=3)]
        del junk
        return out

    # two instances passed about one time in three without the fix; four never did (6 of 6)
    a, *others = [images(k) for k in (1, 2, 3, 5)]
    for b in others:
        assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))


def test_task_assignment_rule():
    """The rule both envs share: reassign among open tasks only when the assigned one completes."""
    from mtd.envs.assignment import TaskAssignment

    rng = np.random.default_rng(0)
    ta = TaskAssignment(4, [0, 0, 1, 0])
    assert ta.reset(rng) == 2 and ta.onehot().tolist() == [0, 0, 1, 0]
    now, under = ta.update(np.array([True, False, False, False]), rng)  # off-assignment
    assert now.tolist() == [True, False, False, False] and under == 2 and ta.assigned == 2
    now, under = ta.update(np.array([True, False, True, False]), rng)  # cumulative flags
    assert now.tolist() == [False, False, True, False] and under == 2
    assert ta.assigned in (1, 3)  # an open task
    now, _ = ta.update(np.ones(4, bool), rng)
    assert ta.all_done and now.tolist() == [False, True, False, True]
    assert ta.assigned in (1, 3)  # nothing left to assign: unchanged


def test_reassignment_is_uniform_over_the_open_tasks():
    """Design 3: a reassignment draws uniformly among the tasks still open; "the first open
    task" or any other bias passed the test above. 30,000 draws over 3 open tasks: each within
    5 standard deviations of 10,000 (a first-open rule puts 30,000 on one)."""
    from mtd.envs.assignment import TaskAssignment

    rng = np.random.default_rng(0)
    counts = np.zeros(5, int)
    for _ in range(30_000):
        ta = TaskAssignment(5, [1, 0, 0, 0, 0])
        ta.reset(rng)
        ta.update(np.array([True, True, False, False, False]), rng)  # 0 completes, 1 too
        counts[ta.assigned] += 1
    sd = np.sqrt(30_000 * (1 / 3) * (2 / 3))
    assert counts[:2].sum() == 0 and np.all(np.abs(counts[2:] - 10_000) < 5 * sd), counts


def _world(env):
    w = env._world
    objects = [(type(o).__name__, tuple(int(v) for v in o.pos)) for o in w.objects]
    _, keys, pos, *_ = w.random.get_state()
    return w._mat_map.copy(), objects, keys.copy(), pos


@pytest.mark.skipif(not worldgen.AVAILABLE, reason="needs numba")
def test_compiled_world_generation_makes_crafters_worlds():
    """Cell for cell, object for object (in order) and the random state after generation, on
    64 worlds of two areas and 4 each of small and odd ones; then the same game for 100
    steps."""
    seen = set()
    small = [(1, 1), (1, 7), (7, 1), (9, 13), (13, 5)]
    for area in [(64, 64), (48, 40)] + small:
        for seed in range(4 if area in small else 32):
            ref = make_deterministic(crafter.Env(area=area, seed=seed))
            fast = make_deterministic(crafter.Env(area=area, seed=seed))
            assert worldgen.install(fast)
            for _ in range(2 if seed < 4 else 1):  # later episodes draw new world seeds
                assert np.array_equal(ref.reset(), fast.reset())
                (mat_r, obj_r, key_r, pos_r), (mat_f, obj_f, key_f, pos_f) = (
                    _world(ref), _world(fast))
                assert np.array_equal(mat_r, mat_f), (area, seed)
                assert obj_r == obj_f and len(obj_r) >= (1 if area in small else 2), (area, seed)
                assert np.array_equal(key_r, key_f) and pos_r == pos_f, (area, seed)
                seen |= {ref._world._mat_names[i] for i in np.unique(mat_r)}
                seen |= {kind for kind, _ in obj_r}
            rng = np.random.default_rng(seed)
            for _ in range(100 if seed < 4 and area not in small else 0):
                action = int(rng.integers(17))
                out_r, out_f = ref.step(action), fast.step(action)
                assert np.array_equal(out_r[0], out_f[0]) and out_r[1:3] == out_f[1:3]
    # every material and creature the generator places occurs in these worlds
    assert {"grass", "water", "stone", "tree", "sand", "path", "lava", "coal", "iron",
            "diamond", "Cow", "Zombie", "Skeleton", "Player"} <= seen, seen


def test_multitask_crafter_uses_the_compiled_generator_and_can_opt_out():
    assert MultiTaskCrafter(seed=0).fast_worldgen is worldgen.AVAILABLE
    slow = MultiTaskCrafter(seed=3, fast_worldgen=False)
    assert slow.fast_worldgen is False
    fast = MultiTaskCrafter(seed=3)
    obs_s, _ = slow.reset()
    obs_f, _ = fast.reset()
    assert np.array_equal(obs_s["image"], obs_f["image"])
    assert np.array_equal(slow._env._world._mat_map, fast._env._world._mat_map)


def test_random_demo_plays_scores_and_repeats(capsys):
    """``python -m mtd.demo`` (``make random-demo``): the random policy's episodes, their
    per-task table and scores; the same seed plays the same episodes."""
    from mtd import demo

    assert demo.main(["--episodes", "2", "--seed", "3"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("random policy: 2 episodes, ")
    assert "Overall score" in out and "over 2 episodes" in out and "collect_wood" in out
    a, b = demo.run_random(2, 3), demo.run_random(2, 3)
    assert [s["length"] for s in a] == [s["length"] for s in b]
    assert all(np.array_equal(x["completed"], y["completed"]) for x, y in zip(a, b))
    with pytest.raises(SystemExit) as exc:
        demo.main(["--episodes", "0"])
    assert exc.value.code == 2 and "--episodes must be at least 1" in capsys.readouterr().err
    for seed in ("-1", str(2**32)):  # numpy's seeds; -1 was a numpy traceback
        with pytest.raises(SystemExit) as exc:
            demo.main(["--seed", seed])
        assert exc.value.code == 2
        assert f"--seed must be an integer in [0, 2**32), got {seed}" in capsys.readouterr().err


def test_every_episode_gets_the_full_time_limit():
    """E2: reset zeroes the step counter, so the second episode is truncated at `length` too."""
    env = MultiTaskCrafter(area=(16, 16), length=4)
    noop = env.action_names.index("noop")
    for _ in range(2):
        env.reset(seed=0)
        truncs = [env.step(noop)[3] for _ in range(4)]
        assert truncs == [False, False, False, True]


def test_completing_the_last_open_task_terminates_even_on_the_last_step():
    """E3, E7 (design 3: terminated when every task is completed; truncated only at the time
    limit of an episode that did not terminate; discount 0 only on death)."""
    last = TASK_INDEX["collect_stone"]
    env = MultiTaskCrafter(area=(16, 16), length=3, assignment=np.eye(NUM_TASKS)[last])
    env.reset(seed=2)
    noop = env.action_names.index("noop")
    env.step(noop), env.step(noop)
    env._tasks.completed[:] = True  # every other task already done this episode
    env._tasks.completed[last] = False
    env._env._player.achievements[TASKS[last]] = 1  # unlocked by the next step
    obs, r, term, trunc, info = env.step(noop)
    assert info["task_completed"][last] and r >= 0.9
    assert term and not trunc and info["discount"] == 1.0


def test_unseeded_resets_draw_new_worlds_from_the_envs_rng():
    """E6: every world seed comes from the env's RNG; one seed fixes all later episodes, which
    differ from each other (the same world every episode would train on one map)."""
    def worlds(env):
        out = []
        for _ in range(3):
            env.reset()
            out.append((env._env._seed, env._env._world._mat_map.copy()))
        return out

    a = worlds(MultiTaskCrafter(area=(16, 16), seed=3))
    b = worlds(MultiTaskCrafter(area=(16, 16), seed=3))
    assert [s for s, _ in a] == [s for s, _ in b]  # reproducible
    assert len({s for s, _ in a}) == 3
    assert not np.array_equal(a[0][1], a[1][1]) and not np.array_equal(a[1][1], a[2][1])


def test_task_index_is_the_position_in_tasks():
    """K2 (design 2: a task's index is its position in TASKS)."""
    assert TASK_INDEX == {name: i for i, name in enumerate(TASKS)}
    assert TASK_INDEX["collect_coal"] == 0 and TASK_INDEX["wake_up"] == NUM_TASKS - 1
