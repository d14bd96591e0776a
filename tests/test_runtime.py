"""The Ray runtime on a local cluster of a head and 2 worker nodes; faults; resume.

These tests assert counts, files and states, never timings. Every cluster is started by a
fixture in a temporary directory and shut down with all its processes, pass or fail.
"""

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import ray

from mtd import runlog
from mtd.config import config_to_dict, load_config
from mtd.loop import env_spec
from mtd.runtime.driver import actor_name, run_training
from ray_helpers import local_cluster, temp_ray_dir
from replay_helpers import random_episode

REPO = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.timeout(900)


def tiny_cfg(*extra):
    return load_config("test", ["run.num_env_actors=2", "run.num_shards=2", *extra])


def check_run_dir(run_dir: Path):
    assert (run_dir / "checkpoints" / "latest.ckpt").is_file()
    assert list((run_dir / "tb").rglob("events.out.tfevents.*"))
    lines = runlog.read_stats(run_dir / "stats.jsonl")
    assert lines and all("achievement_wake_up" in line for line in lines)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert json.loads((run_dir / "run.json").read_text())["strategy"] == summary["strategy"]
    return summary, lines


def expected_updates(cfg, env_steps):
    return (env_steps - cfg.replay.prefill) // cfg.run.train_every


@pytest.mark.parametrize("prioritize", [False, True])
def test_shard_actor_weighting_and_the_learners_split(tmp_path, prioritize):
    """The shard actor samples with replay.prioritize_ends (episodes equally likely) or
    without (windows uniform over starts) and reports the size the learner splits a batch
    by: episodes or steps. Plain Python, no cluster."""
    import numpy as np

    from mtd.runtime.actors import ShardActor, _split

    from mtd.records import decode, encode

    actor = ShardActor(10_000, str(tmp_path / "shard"), "all", 0, prioritize)
    rng = np.random.default_rng(0)
    for m in (4, 99):  # 5 and 100 entries: 1 and 96 starts for L = 5
        actor.add(encode(random_episode(rng, max_steps=m, p_death=0, p_complete=0)))
    episodes = []
    for _ in range(10):
        batch, size = actor.sample(64, 5)
        episodes.append(decode(batch)["episode"])
    assert size == {"steps": 103, "episodes": 2}  # env steps: 4 + 99
    short = float(np.mean(np.concatenate(episodes) == 0))
    assert (0.4 < short < 0.6) if prioritize else (short < 0.05)  # 1/2 or 1/97
    assert _split(16, [size["episodes"], 0], rng) == [16, 0]
    assert sum(_split(16, [3, 5], rng)) == 16 and _split(16, [0, 0], rng) == [0, 0]
    assert not ray.is_initialized()  # plain Python started no Ray of its own


def test_the_learner_samples_around_a_shard_without_candidates(tmp_path, monkeypatch):
    """Under fc a shard whose episodes complete nothing has no window to give: it answers
    [None, size with candidates False] (it raised, which failed the learner) and the learner
    takes the whole batch from the other shards; when no shard can give one, the learner
    fails naming why. Plain Python: handles stand in for Ray's."""
    import numpy as np

    from mtd.records import encode
    from mtd.replay import NoCandidateError
    from mtd.runtime import actors

    rng = np.random.default_rng(3)
    good = actors.ShardActor(10_000, str(tmp_path / "s0"), "fc", 0)
    barren = actors.ShardActor(10_000, str(tmp_path / "s1"), "fc", 1)
    while good.size()["episodes"] < 5:
        record = random_episode(rng, max_steps=30, p_death=0, p_complete=0.3)
        if record["task_completed"].any():
            good.add(encode(record))
    for _ in range(5):
        barren.add(encode(random_episode(rng, max_steps=30, p_death=0, p_complete=0)))
    part, size = barren.sample(4, 5)
    assert part is None and size["candidates"] is False and "no candidate" in size["error"]

    monkeypatch.setattr(actors.ray, "get", lambda x, **kw: x)
    learner = actors.Learner.__new__(actors.Learner)
    learner.cfg = load_config("test", ["replay.batch=16", "replay.length=5"])
    learner.shards = [_Handle(size=good.size, sample=good.sample),
                      _Handle(size=barren.size, sample=barren.sample)]
    learner.rng, learner._sizes, learner._size_key = rng, None, "steps"
    learner._requests, learner._barren = 0, {}
    batch, tries = None, 0
    while batch is None:
        tries += 1
        batch = learner._gather(learner._request())
    assert batch["image"].shape[:2] == (16, 5) and tries <= 2
    assert list(learner._barren) == [1]
    learner.shards[0] = learner.shards[1]  # now neither shard has a candidate
    learner._sizes = None
    with pytest.raises(NoCandidateError, match="no replay shard can be sampled: shard 1"):
        for _ in range(3):
            learner._gather(learner._request())


class _Handle:
    """A stand-in for a Ray actor handle: ``handle.method.remote(*args)`` calls ``fn``."""

    def __init__(self, **methods):
        for name, fn in methods.items():
            setattr(self, name, type("M", (), {"remote": staticmethod(fn)})())


def test_no_pickle_on_the_data_path(tmp_path):
    """Episode records, batches and weights cross Ray as mtd.records bytes and everything else
    the actors exchange as plain values: msgpack packs each payload without a fallback, so Ray
    serializes them with msgpack, not pickle. Plain Python, no cluster."""
    import msgpack
    import numpy as np

    from mtd.model import Agent, Policy
    from mtd.records import REQUIRED, decode
    from mtd.runtime.actors import EnvActor, ShardActor

    cfg = load_config("test")
    spec = env_spec(cfg)
    sent, lines = [], []
    shard = ShardActor(10_000, str(tmp_path / "shard"), "cpa", 0, True)

    def add(data):
        sent.append(data)
        return shard.add(data)

    env_actor = EnvActor(0, config_to_dict(cfg), spec, _Handle(report_episodes=lines.extend),
                         [_Handle(add=add)], seed=0, max_pending=10**6)
    finished = []
    while len(finished) < 2:
        finished += env_actor.collector.step(None)
    env_actor._send(finished)

    from ray._private.serialization import MessagePackSerializer

    def plain(value):
        """Ray's own msgpack serializer packs ``value`` without handing any part of it to its
        pickle fallback (plain msgpack would accept tuples, which Ray pickles)."""
        fallen = []

        def fallback(obj):
            fallen.append(type(obj).__name__)
            return b""

        MessagePackSerializer.dumps(value, python_serializer=fallback)
        assert not fallen, f"{fallen} would go through pickle"
        return True

    with pytest.raises(AssertionError, match="tuple"):
        plain((b"x", {"steps": 1}))  # the check can fail

    assert len(sent) == len(finished) and all(isinstance(d, bytes) and plain(d) for d in sent)
    keys = set()
    for item, data in zip(finished, sent):
        got = decode(data)
        assert all(np.array_equal(got[k], item.record[k]) for k in REQUIRED)
        keys.add(int(got["episode_key"]))  # each episode its own key (idempotent retries)
    assert len(keys) == len(finished)
    assert shard.add(sent[0]) == 0 and shard.shard.num_episodes == len(finished)
    assert plain(lines) and len(lines) == len(finished)
    stored = shard.shard.episode(0)
    assert all(np.array_equal(stored[k], finished[0].record[k]) for k in REQUIRED)
    reply = shard.sample(cfg.replay.batch, cfg.replay.length)
    assert plain(reply) and plain(shard.stats())
    batch = decode(reply[0])
    assert batch["image"].shape[:2] == (cfg.replay.batch, cfg.replay.length)
    agent = Agent(cfg, spec["num_tasks"], spec["num_actions"], spec["image_shape"])
    from mtd.records import encode

    payload = encode(agent.get_weights())  # what Learner.publish puts
    assert plain(payload)
    policy = Policy(cfg, spec["num_tasks"], spec["num_actions"], spec["image_shape"])
    policy.set_weights(decode(payload))
    assert policy.version == agent.updates
    with pytest.raises(TypeError, match="bytes of mtd.records.encode"):
        shard.add(finished[0].record)  # a dict would go through Ray's pickle
    import asyncio

    from mtd.runtime.coordinator import Coordinator

    async def answer():
        c = Coordinator(10, 0, 100, 0.05)
        await c.publish(1, ["ref"])  # an ObjectRef in real use: Ray passes refs itself
        return await c.latest(0, timeout=0)

    assert plain(asyncio.run(answer()))
    assert not ray.is_initialized()


def test_a_resumed_run_plays_new_worlds():
    """An env actor of a resumed run (segment 1) seeds its envs apart from the first start's,
    which the first episodes would otherwise repeat."""
    import numpy as np

    from mtd.runtime.actors import EnvActor

    cfg = load_config("test")
    spec = env_spec(cfg)

    def first_images(segment):
        actor = EnvActor(0, config_to_dict(cfg), spec, None, [None], seed=0, segment=segment)
        return [env.reset()[0]["image"] for env in actor.collector.envs]

    a, b, again = first_images(0), first_images(1), first_images(0)
    assert all(np.array_equal(x, y) for x, y in zip(a, again))  # still deterministic
    assert not any(np.array_equal(x, y) for x, y in zip(a, b))


def test_eval_rounds_play_the_worlds_of_their_round():
    """The evaluator's worlds were seed * 7 + 100_003 + 1000 * rounds played: a restarted
    evaluator or a resumed run evaluated on the first rounds' worlds again. Now round k (after
    update k * eval_every) has its own worlds and samples, whoever plays it."""
    from mtd.runtime.actors import EvalActor

    cfg = load_config("tiny", ["run.eval_every=100", "run.eval_episodes=3"])
    spec = env_spec(cfg)

    def actor(seed=0):
        return EvalActor(config_to_dict(cfg), spec, None, seed)

    a, restarted = actor(), actor()
    assert a.round_seeds(100) == a.round_seeds(199) == restarted.round_seeds(150)
    # a run resumed at update 350 evaluated round 3 (its last, at 300) again first
    assert a.first_at == 100 and EvalActor(config_to_dict(cfg), spec, None, 0, 350).first_at == 400
    assert EvalActor(config_to_dict(cfg), spec, None, 0, 400).first_at == 500
    rounds = [a.round_seeds(100 * k) for k in range(1, 5)] + [actor(1).round_seeds(100)]
    flat = [s for r in rounds for s in r]
    assert len(rounds[0]) == 4 and len(set(flat)) == len(flat)

    def played(ev, version):
        return sorted(json.dumps({k: v for k, v in line.items() if k != "time"},
                                 sort_keys=True) for line in ev._play(version))

    first = played(a, 300)
    played(a, 100)  # a restart (a fresh actor) or an earlier round does not shift round 3
    assert played(restarted, 300) == first and played(a, 300) == first
    assert len(first) == 3 and played(a, 400) != first


def test_env_actor_seeds_never_repeat_across_seeds_actors_and_resumes():
    """Seed 0's first resume played seed 1's worlds (envs 0-4 of one = envs 3-7 of the other)
    with the arithmetic seeds; hashed ones share nothing over a sweep's grid."""
    from mtd.runtime.actors import actor_seeds

    grid = [actor_seeds(seed, index, segment, nonce, 8) for seed in range(4)
            for index in range(8) for segment in range(4) for nonce in (0, 7)]
    flat = [s for seeds in grid for s in seeds]
    assert len(flat) == 4 * 8 * 4 * 2 * 9 and len(set(flat)) == len(flat)
    assert actor_seeds(1, 2, 3, 0, 8) == actor_seeds(1, 2, 3, 0, 8)  # deterministic
    assert all(0 <= s < 2**32 for s in flat)


def test_shard_and_learner_seeds_differ_per_resume_restart_and_stream(tmp_path):
    """A shard's sampling seed and the learner's batch-split seed were ``seed * 100 + i`` and
    ``seed`` (+7919 / +31 once restarted): every --resume and every restart drew the same
    sample indices again. Now hashed apart, and from the env actors' seeds."""
    import numpy as np

    from mtd.records import decode, encode
    from mtd.runtime.actors import (LEARNER_STREAM, SHARD_STREAM, ShardActor, actor_seeds,
                                    stream_seed)

    keys = [(stream, seed, index, segment, nonce) for stream in (SHARD_STREAM, LEARNER_STREAM)
            for seed in range(3) for index in range(4) for segment in range(3)
            for nonce in (0, 5, 9)]
    seeds = [stream_seed(*k) for k in keys]
    env = {s for seed in range(3) for index in range(4) for segment in range(3)
           for nonce in (0, 5, 9) for s in actor_seeds(seed, index, segment, nonce, 8)}
    assert len(set(seeds)) == len(keys) and not env & set(seeds)
    assert stream_seed(SHARD_STREAM, 1, 2, 0, 0) == stream_seed(SHARD_STREAM, 1, 2, 0, 0)
    assert stream_seed(SHARD_STREAM, 1, 0, 0, 0) != stream_seed(SHARD_STREAM, 0, 100, 0, 0)
    # the shard actor samples with its stream: another segment, other windows from one replay
    rng = np.random.default_rng(0)
    episodes = [encode(random_episode(rng, max_steps=40, p_death=0)) for _ in range(6)]
    draws = []
    for i, segment in enumerate((0, 0, 1)):
        shard = ShardActor(10_000, str(tmp_path / f"s{i}"), "all", 0, segment=segment)
        for e in episodes:
            shard.add(e)
        draws.append(decode(shard.sample(8, 5)[0])["image"])
    assert np.array_equal(draws[0], draws[1]) and not np.array_equal(draws[0], draws[2])


def test_env_actors_sample_their_actions_apart():
    """Each env actor's policy copy samples with its own seed (they all had the default one,
    so with the same weights and near-uniform probabilities they took the same actions), and
    an actor rebuilt with the same arguments samples as before."""
    import torch

    from mtd.model import Agent
    from mtd.runtime.actors import EnvActor

    cfg = load_config("test")
    spec = env_spec(cfg)
    weights = Agent(cfg, spec["num_tasks"], spec["num_actions"], spec["image_shape"],
                    seed=0).get_weights()

    def draws(index):
        actor = EnvActor(index, config_to_dict(cfg), spec, None, [None], seed=0)
        policy = actor._make_policy()
        policy.set_weights(weights)
        return torch.rand(8, generator=policy.generator)

    first, second, again = draws(0), draws(1), draws(0)
    assert torch.equal(first, again) and not torch.equal(first, second)


def test_resume_after_sigterm(tmp_path):
    """SIGTERM stops a run with a final checkpoint; --resume continues it to the budget with
    its counters, replay and weights."""
    with temp_ray_dir() as ray_tmp:  # the launches' embedded Ray, cleaned up with its processes
        _resume_after_sigterm(tmp_path, ray_tmp)


def _resume_after_sigterm(tmp_path, ray_tmp):
    run_dir = tmp_path / "run"
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env["RAY_TMPDIR"] = ray_tmp
    # run.shard_resource: the embedded Ray defines it (it left the shards unplaced for ever),
    # for the first start and the resume, which takes it from run.json
    cmd = [sys.executable, "-m", "mtd.launch", "--strategy", "cpa", "--config", "test",
           "--steps", "3000", "--logdir", str(run_dir), "--no-progress",
           "--set", "run.shard_resource=replay"]
    proc = subprocess.Popen(cmd, env=env, cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.time() + 300
        while time.time() < deadline:
            state = runlog._read_json(run_dir / "state.json") if run_dir.exists() else None
            if state and state["updates"] >= 20:
                break
            assert proc.poll() is None, proc.stdout.read()
            time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        output, _ = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, output
    first = json.loads((run_dir / "summary.json").read_text())
    assert not first["finished"] and first["stopped_by_signal"]
    assert (run_dir / "checkpoints" / "latest.ckpt").is_file()
    ckpt_updates = json.loads((run_dir / "checkpoints" / "learner.json").read_text())["updates"]
    assert ckpt_updates == first["updates"]
    episodes_on_disk = len(list((run_dir / "replay").rglob("*.mtde")))
    assert episodes_on_disk > 0
    cfg = load_config("test")
    bigger = 2 * cfg.replay.capacity
    stale = run_dir / "checkpoints" / ".latest.ckpt.k1ll3d_x.tmp"  # a save killed mid-write
    stale.write_bytes(b"x" * 1000)
    # --steps on a resume must pass the steps taken (refused before Ray starts), and a larger
    # budget extends the run: it goes on to 1200 steps more, and run.json records it
    budget = first["env_steps"] + 1200
    refused = subprocess.run([sys.executable, "-m", "mtd.launch", "--resume", str(run_dir),
                              "--steps", str(first["env_steps"])], env=env, cwd=REPO,
                             capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and "is not above the" in refused.stderr, refused.stderr
    out = subprocess.run([sys.executable, "-m", "mtd.launch", "--resume", str(run_dir),
                          "--steps", str(budget),
                          "--set", f"replay.capacity={bigger}", "--no-progress"], env=env,
                         cwd=REPO, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    assert f"at {first['env_steps']} env steps, {ckpt_updates} updates" in out.stdout
    final = json.loads((run_dir / "summary.json").read_text())
    # run.json follows the run: the next --resume starts from the grown capacity (it fell
    # back to the first start's, and the shards deleted the episodes beyond it)
    info = runlog.read_run_info(run_dir)
    assert info["config"]["replay"]["capacity"] == bigger and info["steps"] == budget
    assert [r["env_steps"] for r in info["resumes"]] == [first["env_steps"]]
    from mtd import launch

    plan = launch.prepare(launch.parse_args(["--resume", str(run_dir), "--steps",
                                             str(budget + 1000)]))
    assert plan["cfg"].replay.capacity == bigger and plan["steps"] == budget + 1000  # kept
    with pytest.raises(launch.UsageError, match=f"of its budget of {budget}, so it is finish"):
        launch.prepare(launch.parse_args(["--resume", str(run_dir)]))  # the budget is kept
    # the resumed segment acted with the checkpoint's weights from its first step
    resumed = [line for line in runlog.read_stats(run_dir / "stats.jsonl")
               if line["env_step"] > first["env_steps"]]
    assert resumed and all(line["policy_version"] > 0 for line in resumed)
    assert not stale.exists()  # the learner cleaned it up
    assert final["finished"] and final["env_steps"] >= budget
    assert final["updates"] == expected_updates(cfg, final["env_steps"])
    assert final["learner_restored"] is True
    assert final["episodes"] > first["episodes"]
    assert final["replay_episodes"] >= min(episodes_on_disk, 1)
    # TensorBoard: each segment's driver and learner wrote the purge marker of the step they
    # went on from (a kill after the last state.json hides what came after it)
    assert _purge_steps(run_dir / "tb") == [1, first["env_steps"] + 1]
    assert _purge_steps(run_dir / "tb" / "learner") == [1, ckpt_updates + 1]


def _purge_steps(tb_dir):
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
    from tensorboard.compat.proto.event_pb2 import SessionLog

    return [event.step for path in sorted(tb_dir.glob("events.out.tfevents.*"))
            for event in EventFileLoader(str(path)).Load()
            if event.HasField("session_log") and event.session_log.status == SessionLog.START]


@pytest.fixture(scope="module")
def cluster():
    # the workers define `replay`, as cluster/'s do: run.shard_resource=replay keeps the
    # 0-CPU shards and evaluator off the 0-CPU head
    with local_cluster(workers=2, cpus_per_worker=2, head_cpus=0,
                       worker_resources={"replay": 100}) as (c, worker_ids):
        yield c, worker_ids


def test_cluster_run(cluster, tmp_path):
    _, workers = cluster
    # the first greedy round at update 40 of 150: it must end before the run does
    cfg = tiny_cfg("run.eval_every=40", "run.eval_episodes=2", "run.learner_threads=2",
                   "run.shard_resource=replay")
    steps = 2000
    summary = run_training(cfg, "test", "cpa", steps, 0, tmp_path / "run", env_spec(cfg),
                           progress=False, log=lambda *a: None)
    summary, lines = check_run_dir(tmp_path / "run")
    assert summary["finished"] and summary["env_steps"] >= steps
    assert summary["env_steps"] - steps < cfg.run.num_env_actors * cfg.run.envs_per_actor
    assert summary["updates"] == expected_updates(cfg, summary["env_steps"])
    assert summary["train_ratio_achieved"] == pytest.approx(1 / cfg.run.train_every, rel=0.05)
    # the learner runs run.learner_threads torch threads on its run.learner_cpus (1) CPU,
    # also after its numba kernels have started numba's thread pool
    assert summary["learner_threads"] == 2 and cfg.run.learner_cpus == 1
    assert sorted(summary["env_actor_nodes"]) == sorted(workers)  # one env actor per worker
    assert summary["shard_nodes"] and set(summary["shard_nodes"]) <= set(workers)  # not the head
    assert all(n > 0 for n in summary["replay_episodes_per_shard"])  # every shard got data
    assert all(v > 0 for v in summary["policy_versions"])  # actors ran the learner's policy
    # scored up to the budget, as the report and the sweep score (Crafter's cut); the grants
    # pass the budget by less than a grant unit, and no line is stamped past it
    assert summary["episodes"] == len([l for l in lines if l["env_step"] <= steps]) > 0
    assert max(l["env_step"] for l in lines) <= steps
    assert summary["replay_per_variation"]["PaFc"] + summary["replay_per_variation"]["PaNc"] > 0
    assert {"overall_score", "assigned_score", "overall_rates"} <= set(summary)
    assert max(line["policy_version"] for line in lines) > 0
    # the TensorBoard tags docs/results.md lists, driver's against env steps, learner's apart
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    def tags(folder):
        acc = EventAccumulator(str(folder), size_guidance={"scalars": 0})
        acc.Reload()
        return set(acc.Tags()["scalars"])

    driver_tags, learner_tags = tags(tmp_path / "run" / "tb"), tags(tmp_path / "run" / "tb" /
                                                                    "learner")
    names = env_spec(cfg)["task_names"]
    assert {f"{kind}/{name}" for kind in ("success_rolling", "success_cumulative",
                                          "assigned_rolling") for name in names} <= driver_tags
    assert {"score/overall_rolling", "score/assigned_rolling", "score/overall_cumulative",
            "score/assigned_cumulative", "episode/length", "episode/return", "episodes",
            "run/fps", "run/updates", "run/train_ratio_achieved", "run/train_ratio_target",
            "run/policy_lag_episodes", "replay/steps", "replay/episodes",
            "learner/wait_fraction", "learner/updates_per_s"} <= driver_tags, driver_tags
    assert any(t.startswith("replay/samples_") for t in driver_tags)
    assert any(t.startswith("eval_greedy/") for t in driver_tags)
    assert {"train/model_loss", "learner/updates_per_s"} <= learner_tags, learner_tags
    assert len([t for t in learner_tags if t.startswith("train/")]) >= 10
    evals = runlog.read_stats(tmp_path / "run" / "eval.jsonl")  # greedy, labelled, apart
    assert evals and all(line["mode"] == "eval" for line in evals)
    assert all(line["policy_version"] >= 40 for line in evals)
    assert summary["eval"]["episodes"] == len([l for l in evals if l["env_step"] <= steps])
    assert summary["policy_lag_mean"] is not None and summary["policy_lag_mean"] >= 0
    # weights are long-polled: about one call per actor per broadcast, not one per env step
    broadcasts = summary["updates"] // cfg.run.broadcast_every + 2  # + the first and the last
    assert cfg.run.num_env_actors <= summary["weights_long_polls"]
    assert summary["weights_long_polls"] <= cfg.run.num_env_actors * (broadcasts + 1)


def _run_in_thread(cfg, steps, run_dir, strategy="ac"):
    out = {}

    def target():
        try:
            out["summary"] = run_training(cfg, "test", strategy, steps, 1, run_dir,
                                          env_spec(cfg), progress=False, log=lambda *a: None)
        except BaseException as exc:  # surfaced by the test
            out["error"] = exc

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    return thread, out


def _stop_if_running(thread, run_dir):
    """After a failed test: the run in ``thread`` (signals cannot reach a driver off the main
    thread) is stopped through its coordinator, else its actors are killed, so that it does
    not hold the module cluster's CPUs and starve the next test's actors."""
    if not thread.is_alive():
        return
    with contextlib.suppress(Exception):
        ray.get(ray.get_actor(actor_name(run_dir, "coordinator")).stop.remote(), timeout=30)
    thread.join(timeout=120)
    if thread.is_alive():
        roles = ["coordinator", "learner", "eval"] + [f"{kind}-{i}" for kind in ("env", "shard")
                                                      for i in range(8)]
        for role in roles:
            with contextlib.suppress(Exception):
                ray.kill(ray.get_actor(actor_name(run_dir, role)), no_restart=True)
        thread.join(timeout=60)


@pytest.fixture
def start_run(cluster):
    """``start_run(cfg, steps, run_dir)`` -> (thread, out) of :func:`_run_in_thread`; a run
    still going when the test ends (it failed) is stopped."""
    started = []

    def start(*args, **kwargs):
        thread, out = _run_in_thread(*args, **kwargs)
        started.append((thread, args[2]))
        return thread, out

    yield start
    for thread, run_dir in started:
        _stop_if_running(thread, run_dir)


def _replace_dir_with_file(path: Path, scratch: Path) -> None:
    """Puts a file where the directory ``path`` was, each step atomic: an episode or
    checkpoint written meanwhile recreates the directory (``atomic_write_bytes`` makes its
    parent), which is then moved away again (an rmtree and a write raced with that)."""
    blocker = scratch / f"blocker-{path.name}"
    for i in range(100):
        blocker.write_text("not a directory")
        if path.is_dir():
            os.rename(path, scratch / f"moved-{path.name}-{i}")
        try:
            os.replace(blocker, path)
            break
        except OSError:  # recreated between the two steps (a directory, maybe not empty)
            continue
    assert path.is_file()


def _status(run_dir):
    return ray.get(ray.get_actor(actor_name(run_dir, "coordinator")).status.remote())


def _wait(run_dir, pred, timeout=300):
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            status = _status(run_dir)
            if pred(status):
                return status
        except ValueError:  # not created yet
            pass
        time.sleep(0.2)
    raise AssertionError(f"condition not reached within {timeout} s")


def _eval_lines_after(run_dir, version, timeout=300):
    """Waits for a greedy round of a policy newer than ``version`` in ``eval.jsonl``."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        lines = runlog.read_stats(run_dir / runlog.EVAL_STATS)  # a torn last line is left out
        if any(line["policy_version"] > version for line in lines):
            return lines
        time.sleep(0.2)
    raise AssertionError(f"no greedy round after version {version} within {timeout} s")


def test_faults_env_actor_shard_evaluator_and_learner(start_run, tmp_path):
    """Kill an env actor, a replay shard, the greedy evaluator and the learner mid-run: the
    run goes on and ends with every counter right; the shard comes back with its persisted
    episodes, the evaluator with its rounds (Ray retries its ``run`` on the new actor)."""
    cfg = tiny_cfg("run.checkpoint_every=20", "run.eval_every=10", "run.eval_episodes=1")
    steps, run_dir = 2000, tmp_path / "run"  # 150 updates: 90 after the learner's kill
    thread, out = start_run(cfg, steps, run_dir)
    before_kill = max(line["policy_version"] for line in _eval_lines_after(run_dir, 0))
    ray.kill(ray.get_actor(actor_name(run_dir, "eval")), no_restart=False)
    _wait(run_dir, lambda s: s["updates"] >= 30)
    ray.kill(ray.get_actor(actor_name(run_dir, "env-0")), no_restart=False)
    shard = ray.get_actor(actor_name(run_dir, "shard-0"))
    before = ray.get(shard.size.remote())["episodes"]
    assert before > 0
    ray.kill(shard, no_restart=False)
    after = ray.get(shard.size.remote())  # the call waits for the restarted shard
    assert after["episodes"] >= before
    files = list((run_dir / "replay" / "shard_0").glob("*.mtde"))
    assert len(files) >= before
    _wait(run_dir, lambda s: s["updates"] >= 60)
    ray.kill(ray.get_actor(actor_name(run_dir, "learner")), no_restart=False)
    thread.join(timeout=600)
    assert not thread.is_alive() and "error" not in out, out.get("error")
    summary, _ = check_run_dir(run_dir)
    assert summary["finished"] and summary["learner_restored"] is True
    assert summary["updates"] == expected_updates(cfg, summary["env_steps"])
    assert summary["env_steps"] >= steps
    # the restarted evaluator went on playing greedy rounds of newer weights, one episode each
    evals = runlog.read_stats(run_dir / runlog.EVAL_STATS)
    assert max(line["policy_version"] for line in evals) > before_kill
    assert all(line["mode"] == "eval" and line["policy_version"] >= 10 for line in evals)
    assert summary["eval"]["episodes"] == len([l for l in evals if l["env_step"] <= steps])


def test_a_budget_spent_before_any_episode_ends_stops_the_run_and_says_why(start_run,
                                                                            tmp_path):
    """The launch accepts any budget of at least prefill + one train_every: 40 steps here
    (no prefill) over 4 envs of 1000-step episodes, ~10 steps an env, where no Crafter
    episode can end, so replay never holds data and the learner waited for it forever (the
    run hung). Once every env actor has returned with replay empty, the driver stops the run
    and says why, with a summary."""
    from mtd.runtime.driver import RunError

    cfg = tiny_cfg("replay.prefill=0")
    run_dir = tmp_path / "run"
    thread, out = start_run(cfg, 40, run_dir)
    thread.join(timeout=300)
    assert not thread.is_alive()
    error = out.get("error")
    assert isinstance(error, RunError) and "no episode finished within the budget" in \
        str(error), error
    summary = json.loads((run_dir / "summary.json").read_text())
    assert not summary["finished"] and summary["updates"] == 0
    assert summary["env_steps"] >= 40 and summary["episodes"] == 0
    assert not (run_dir / runlog.EVAL_STATS).exists()  # no greedy evaluation, no eval file
    assert "eval" not in summary


def test_an_env_actor_error_stops_the_run_and_says_why(start_run, tmp_path):
    """A shard that cannot write (its directory replaced by a file, as a full or read-only
    disk would) fails the env actors' adds: Ray retries only dead actors, so the driver stops
    the run, with the learner's checkpoint and summary.json, and raises a RunError naming the
    actor and the error, instead of waiting for steps that no actor takes."""
    from mtd.runtime.driver import RunError

    cfg = tiny_cfg()
    run_dir = tmp_path / "run"
    thread, out = start_run(cfg, 100_000, run_dir)
    _wait(run_dir, lambda s: s["updates"] >= 10)
    for i in range(cfg.run.num_shards):
        _replace_dir_with_file(run_dir / "replay" / f"shard_{i}", tmp_path)
    thread.join(timeout=600)
    assert not thread.is_alive()
    error = out.get("error")
    assert isinstance(error, RunError), error
    assert "env actor" in str(error) and "FileExistsError" in str(error), error
    assert "--resume" in str(error)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert not summary["finished"] and "FileExistsError" in summary["error"]
    assert summary["env_steps"] < 100_000
    assert (run_dir / "checkpoints" / "latest.ckpt").is_file()


def test_a_shard_that_cannot_restart_stops_the_run_with_a_summary(start_run, tmp_path):
    """A shard killed while a file stands in for its directory dies for good (Ray does not
    retry a constructor's error): whichever actor meets the file or the dead shard first stops
    the run, and summary.json is written (the driver crashed on the dead shard's stats
    before, leaving none), without replay figures, which the dead shard cannot give."""
    from mtd.runtime.driver import RunError

    cfg = tiny_cfg()
    run_dir = tmp_path / "run"
    thread, out = start_run(cfg, 100_000, run_dir)
    _wait(run_dir, lambda s: s["updates"] >= 10)
    _replace_dir_with_file(run_dir / "replay" / "shard_0", tmp_path)
    ray.kill(ray.get_actor(actor_name(run_dir, "shard-0")), no_restart=False)
    thread.join(timeout=600)
    assert not thread.is_alive()
    error = out.get("error")
    assert isinstance(error, RunError), error
    # an add may meet the file before the kill (FileExistsError from the live shard), or a
    # call the dead shard ("shard-0 (ShardActor) died in its constructor, which raised ...")
    assert "FileExistsError" in str(error), error
    summary = json.loads((run_dir / "summary.json").read_text())
    assert not summary["finished"] and "FileExistsError" in summary["error"]
    assert summary["replay_steps"] is None  # the dead shard gave no stats at the end


def test_a_learner_error_stops_the_run_with_a_summary(start_run, tmp_path):
    """A learner whose run() fails (its checkpoint directory replaced by a file, so the next
    periodic checkpoint cannot be written) stops the env actors and the run: summary.json
    names the error and a RunError says the periodic checkpoint is what stays."""
    from mtd.runtime.driver import RunError

    cfg = tiny_cfg("run.checkpoint_every=10")
    run_dir = tmp_path / "run"
    thread, out = start_run(cfg, 100_000, run_dir)
    _wait(run_dir, lambda s: s["updates"] >= 5)
    _replace_dir_with_file(run_dir / "checkpoints", tmp_path)
    thread.join(timeout=600)
    assert not thread.is_alive()
    error = out.get("error")
    assert isinstance(error, RunError), error
    assert str(error).startswith("the learner failed: ") and "periodic checkpoint" in str(error)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert not summary["finished"] and summary["error"].startswith("the learner failed: ")
    assert summary["env_steps"] < 100_000 and summary["learner_updates_per_s"] is None


def test_an_actor_whose_constructor_raised_is_named_by_its_error():
    """An actor dying in __init__ reaches the driver as ActorDiedError holding the remote
    traceback: the error line (and summary.json's error) must name the exception, which the
    400-character cut of the colour-coded traceback dropped."""
    import traceback

    from ray._private.utils import format_error_message
    from ray.exceptions import ActorDiedError, RayTaskError

    from mtd.runtime.driver import _first_line

    def deep(n):
        if n:
            deep(n - 1)
        raise FileExistsError(17, "File exists", "/runs/x/checkpoints")

    def constructor_failure(proctitle):
        try:
            deep(12)  # a traceback far longer than 400 characters
        except FileExistsError as exc:
            tb = format_error_message(traceback.format_exc(), task_exception=True)
            return RayTaskError("__init__", tb, exc, proctitle=proctitle)

    raised = "FileExistsError: [Errno 17] File exists: '/runs/x/checkpoints'"
    unnamed = constructor_failure("ray::Learner.__init__")
    assert _first_line(ActorDiedError(unnamed)) == (
        f"ActorDiedError: Learner died in its constructor, which raised {raised}")
    # a named actor of a run, met by another actor's task (the learner sampling a dead shard)
    shard = ActorDiedError(constructor_failure("ray::mtd:/runs/x:shard-0:ShardActor.__init__"))
    # what ray.get raises: an instance of both RayTaskError and its cause's class
    met = RayTaskError("Learner.run", "Traceback ...", shard).as_instanceof_cause()
    assert _first_line(met) == (
        f"ActorDiedError: shard-0 (ShardActor) died in its constructor, which raised {raised}")
    assert _first_line(unnamed) == raised
    assert _first_line(ValueError("two\nlines")) == "ValueError: two lines"


def test_policy_lag_leaves_out_random_and_discarded_versions():
    """Episodes of the random prefill (version 0) have no lag, and after a learner restored
    from an older checkpoint (now at version 10) an episode of the dead learner's version 12
    has none either: it read -2 until the sixteenth session."""
    import numpy as np

    from mtd.runtime.actors import policy_lags

    assert policy_lags([0, 4, 10, 12], 10).tolist() == [6, 0]
    assert policy_lags(np.array([[0, 3], [12, 9]]), 10).tolist() == [7, 1]  # replayed rows
    assert policy_lags([0, 5], 0).tolist() == []


def test_repeated_sigterms_keep_the_clean_stop_and_a_second_ctrl_c_exits():
    """ray job stop signals a sweep job's whole process tree, then the sweep passes SIGTERM on:
    a run gets two and must still checkpoint; only a second Ctrl-C means 'now'."""
    import signal

    from mtd.runtime.driver import _StopFlag

    with _StopFlag() as flag:
        assert not flag.event.is_set()
        for _ in range(3):
            signal.raise_signal(signal.SIGTERM)
        assert flag.event.is_set()
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    with _StopFlag() as flag:  # Ctrl-C first, then Ctrl-C again
        signal.raise_signal(signal.SIGINT)
        assert flag.event.is_set()
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    assert signal.getsignal(signal.SIGTERM) != flag._handle  # handlers restored


def test_env_actors_deal_episodes_round_robin_from_their_own_shard():
    """A3 / A4: each episode goes to the next shard, and actor i starts at shard i % shards
    (every actor starting at shard 0, or never moving on, fills one shard and starves the
    rest). Plain Python: handles stand in for the shards."""
    import types

    from mtd.runtime.actors import EnvActor

    cfg = load_config("test")
    spec = env_spec(cfg)
    got = []
    shards = [_Handle(add=lambda data, i=i: got.append(i)) for i in range(3)]
    actor = EnvActor(1, config_to_dict(cfg), spec, _Handle(report_episodes=lambda lines: None),
                     shards, seed=0, max_pending=10**6)
    import numpy as np

    rng = np.random.default_rng(0)
    items = [types.SimpleNamespace(
        record=random_episode(rng, k=len(spec["task_names"]), max_steps=5), info={})
        for _ in range(5)]
    actor._send(items[:2])
    actor._send(items[2:])
    assert got == [1, 2, 0, 1, 2]


def test_the_learners_batch_split_follows_the_shard_sizes():
    """A5: _split shares a batch in proportion to what each shard holds (uniform windows over
    all shards), not evenly among the non-empty ones."""
    import numpy as np

    from mtd.runtime.actors import _split

    shares = np.array(_split(40_000, [1, 3, 0], np.random.default_rng(0)))
    assert shares.sum() == 40_000 and shares[2] == 0
    assert abs(shares[1] / shares[0] - 3) < 0.2


def test_a_constructor_error_raised_while_handling_another_is_named_by_the_last():
    """D1: a chained traceback ("During handling of the above exception ...") holds two error
    lines; the one the constructor raised is the last."""
    import traceback

    from ray._private.utils import format_error_message
    from ray.exceptions import ActorDiedError, RayTaskError

    from mtd.runtime.driver import _first_line

    try:
        try:
            raise KeyError("shard_dir")
        except KeyError:
            raise FileExistsError(17, "File exists", "/runs/x/replay")
    except FileExistsError as exc:
        tb = format_error_message(traceback.format_exc(), task_exception=True)
        err = ActorDiedError(RayTaskError("__init__", tb, exc,
                                          proctitle="ray::ShardActor.__init__"))
    assert _first_line(err) == ("ActorDiedError: ShardActor died in its constructor, which "
                                "raised FileExistsError: [Errno 17] File exists: "
                                "'/runs/x/replay'")


def test_replay_figures_sum_over_the_shards():
    """D2: summary.json's replay_per_variation adds the shards' counts per key."""
    from mtd.runtime.driver import _sum_dicts

    assert _sum_dicts([{"a": 1, "b": 2}, {"a": 3}, {}, {"b": 5, "c": 1}]) == {
        "a": 4, "b": 7, "c": 1}
    assert _sum_dicts([]) == {}
