"""The run directory format (mtd.runlog): stats lines, torn writes, summaries, the tracker.

Also home of the synthetic run generator that test_report and test_sweep import
(``synthetic_record``, ``write_synthetic_run``): seeded episode records that follow the
env's assignment rules, written with the real StatsWriter.
"""

from __future__ import annotations

import json
import re
import os
import subprocess
import sys
import textwrap
import zlib
from pathlib import Path

import numpy as np
import pytest

from mtd import metrics, runlog
from mtd.records import validate
from mtd.tasks import TASKS

K = len(TASKS)


def synthetic_record(rng: np.random.Generator, p_step: np.ndarray, length: int,
                     p_death: float = 0.0) -> dict:
    """An episode of at most ``length`` steps: open task j completes on a step with
    probability ``p_step[j]``; a completed assigned task is replaced by a random open one; the
    agent dies on a step with probability ``p_death``."""
    k = len(p_step)
    n_max = length + 1
    assigned = np.zeros(n_max, np.int16)
    completed = np.zeros((n_max, k), bool)
    reward = np.zeros((n_max, k), np.float32)
    open_ = np.ones(k, bool)
    assigned[0] = rng.integers(k)
    n = n_max
    for s in range(1, n_max):
        hit = open_ & (rng.random(k) < p_step)
        completed[s] = hit
        reward[s] = hit.astype(np.float32)
        open_ &= ~hit
        current = assigned[s - 1]
        if hit[current] and open_.any():
            current = rng.choice(np.flatnonzero(open_))
        assigned[s] = current
        if not open_.any() or rng.random() < p_death:
            n = s + 1
            break
    terminal = np.zeros(n, bool)
    terminal[-1] = n < n_max
    last = np.zeros(n, bool)
    last[-1] = True
    first = np.zeros(n, bool)
    first[0] = True
    return {"image": np.zeros((n, 1, 1, 3), np.uint8), "action": np.zeros(n, np.int64),
            "assigned": assigned[:n], "task_reward": reward[:n], "task_completed": completed[:n],
            "is_first": first, "is_last": last, "is_terminal": terminal}


def strategy_rates(strategy: str) -> np.ndarray:
    """Per-step completion probabilities, different per strategy (so scores differ)."""
    base = {"nr": 1.0, "aa": 0.8, "fc": 1.5, "cpa": 2.5, "ac": 2.0, "all": 1.1}.get(strategy, 1.3)
    j = np.arange(K)
    return base * 0.02 * np.exp(-j / 4.0)[np.random.default_rng(7).permutation(K)]


def write_synthetic_run(run_dir, strategy: str, seed: int, episodes: int, *, steps: int = 0,
                        finished: bool = True, eval_episodes: int = 0, length: int = 150,
                        config_name: str = "test", config: dict | None = None):
    """A run directory as mtd.launch writes it; returns the records' summaries (train)."""
    run_dir = Path(run_dir)
    rng = np.random.default_rng(zlib.crc32(f"{strategy}-{seed}".encode()))
    p = strategy_rates(strategy) * (1 + 0.3 * rng.standard_normal())
    p = np.clip(p, 0, 0.5)
    config = {"run": {"train_every": 5}} if config is None else config
    runlog.write_run_info(run_dir, runlog.make_run_info(
        strategy, seed, config, config_name, steps or 10**9, TASKS))
    summaries = []
    env_step = 0
    with runlog.StatsWriter(run_dir / runlog.STATS) as w:
        for i in range(episodes):
            rec = synthetic_record(rng, p, length, p_death=0.01)
            env_step += len(rec["is_first"]) - 1
            summaries.append(metrics.episode_summary(rec))
            w.write(runlog.episode_stats(rec, None, TASKS, env_step, policy_version=i))
    if eval_episodes:
        with runlog.StatsWriter(run_dir / runlog.EVAL_STATS) as w:
            for i in range(eval_episodes):
                rec = synthetic_record(rng, p * 1.5, length)
                w.write(runlog.episode_stats(rec, None, TASKS, env_step, i, mode="eval"))
    if finished is not None:
        runlog.write_summary(run_dir, strategy=strategy, seed=seed,
                             config={"run": {"train_every": 5}}, env_steps=env_step,
                             updates=env_step // 5, train_ratio_achieved=0.2,
                             finished=finished, wall_time_s=1.0)
    return summaries


# -- tests -------------------------------------------------------------------------------------

def test_synthetic_records_are_valid_and_complete_tasks():
    rng = np.random.default_rng(0)
    recs = [synthetic_record(rng, np.full(K, 0.01), 200) for _ in range(20)]
    for r in recs:
        assert validate(r) == K
    s = metrics.scores(metrics.episode_summary(r) for r in recs)
    assert s["overall_rates"].max() > 0 and s["assigned_counts"].sum() > 20


def test_episode_stats_line_is_crafter_format_plus_assignment():
    rng = np.random.default_rng(1)
    rec = synthetic_record(rng, np.full(K, 0.02), 300)
    summ = metrics.episode_summary(rec)
    line = runlog.episode_stats(rec, None, TASKS, env_step=1234, policy_version=7,
                                extra={"worker": 3})
    assert line["length"] == len(rec["is_first"]) - 1 == summ["length"]
    assert line["reward"] == pytest.approx(summ["reward"], abs=1e-4)
    for j, name in enumerate(TASKS):
        assert line[f"achievement_{name}"] == int(summ["completed"][j])
    assert line["completed"] == [n for j, n in enumerate(TASKS) if summ["completed"][j]]
    assert line["assigned"] == [n for j, n in enumerate(TASKS) if summ["assigned"][j]]
    assert line["completed_while_assigned"] == [
        n for j, n in enumerate(TASKS) if summ["completed_while_assigned"][j]]
    assert (line["env_step"], line["policy_version"], line["mode"], line["worker"]) == (
        1234, 7, "train", 3)
    assert isinstance(line["time"], float)
    json.dumps(line, allow_nan=False)  # plain JSON types only

    counts = {name: 3 for name in TASKS}
    line = runlog.episode_stats(rec, counts, TASKS, 0, 0, mode="eval")
    assert line["achievement_collect_wood"] == 3 and line["mode"] == "eval"
    # Completion sets still come from the record, not from the counts.
    assert line["completed"] == [n for j, n in enumerate(TASKS) if summ["completed"][j]]


def test_episode_stats_refuses_bad_input():
    rec = synthetic_record(np.random.default_rng(2), np.full(K, 0.01), 50)
    with pytest.raises(ValueError, match="task_names"):
        runlog.episode_stats(rec, None, TASKS[:5], 0, 0)
    with pytest.raises(ValueError, match="reserved"):
        runlog.episode_stats(rec, None, TASKS, 0, 0, extra={"length": 1})
    with pytest.raises(ValueError, match="reserved"):
        runlog.episode_stats(rec, None, TASKS, 0, 0, extra={"achievement_x": 1})
    with pytest.raises(ValueError, match="lacks"):
        runlog.episode_stats(rec, {"wake_up": 1}, TASKS, 0, 0)
    with pytest.raises(ValueError, match="mode"):
        runlog.episode_stats(rec, None, TASKS, 0, 0, mode="greedy")


def test_summaries_from_stats_round_trip_scores(tmp_path):
    rng = np.random.default_rng(3)
    recs = [synthetic_record(rng, np.full(K, 0.015), 200) for _ in range(40)]
    with runlog.StatsWriter(tmp_path / "stats.jsonl") as w:
        for i, r in enumerate(recs):
            w.write(runlog.episode_stats(r, None, TASKS, 100 * i, i))
    lines = runlog.read_stats(tmp_path / "stats.jsonl")
    assert len(lines) == 40
    got = metrics.scores(runlog.summaries_from_stats(lines, TASKS))
    want = metrics.scores(metrics.episode_summary(r) for r in recs)
    for key in ("overall_rates", "assigned_rates", "assigned_counts"):
        np.testing.assert_array_equal(got[key], want[key])
    assert got["overall_score"] == want["overall_score"]
    assert got["assigned_score"] == want["assigned_score"]


def test_crafter_own_stats_lines_are_read_too():
    # Crafter's Recorder writes counts only: completed = count >= 1, never assigned.
    line = {"length": 100, "reward": 2.1, **{f"achievement_{n}": 0 for n in TASKS}}
    line["achievement_wake_up"] = 2
    (s,) = runlog.summaries_from_stats([line], TASKS)
    assert s["completed"].sum() == 1 and s["completed"][TASKS.index("wake_up")]
    assert not s["assigned"].any() and s["length"] == 100
    with pytest.raises(runlog.RunDirError, match="not one of"):
        runlog.summaries_from_stats([{"length": 1, "reward": 0, "completed": ["fly"]}], TASKS)


def test_torn_last_line_is_ignored_and_cut_before_appending(tmp_path):
    path = tmp_path / "stats.jsonl"
    with runlog.StatsWriter(path) as w:
        w.write({"length": 1, "reward": 0.0})
        w.write({"length": 2, "reward": 0.0})
    with open(path, "ab") as f:  # a writer killed mid-line
        f.write(b'{"length": 3, "rew')
    assert [l["length"] for l in runlog.read_stats(path)] == [1, 2]
    with open(path, "ab") as f:  # even a complete JSON object without its newline
        f.write(b'ard": 0}')
    assert [l["length"] for l in runlog.read_stats(path)] == [1, 2]
    with runlog.StatsWriter(path) as w:  # the resumed writer cuts the torn tail
        w.write({"length": 4, "reward": 0.0})
    assert [l["length"] for l in runlog.read_stats(path)] == [1, 2, 4]
    assert path.read_bytes().endswith(b"\n")
    path.write_bytes(b'{"length": 1, "reward": 0}\nnot json\n{"length": 2, "reward": 0}\n')
    with pytest.raises(runlog.RunDirError, match=":2:"):
        runlog.read_stats(path)
    assert runlog.read_stats(tmp_path / "missing.jsonl") == []


@pytest.mark.parametrize("line, match", [
    ('{"length": 5}', "lacks 'reward'"),
    ('{"length": 5, "reward": null}', "reward=None; expected a finite number"),
    ('{"length": 5.5, "reward": 0}', "length=5.5; expected a finite integer"),
    ('{"length": 5, "reward": 0, "env_step": null}', "env_step=None"),
    ('{"length": 5, "reward": 0, "completed": "wake_up"}', "completed='wake_up'; expected a "
                                                           "list of task names"),
    ('{"length": -3, "reward": 0}', "length=-3; expected a finite integer >= 0"),
    ('{"length": 5, "reward": 0, "env_step": -1}', "env_step=-1; expected a finite integer"),
    ('{"length": 5, "reward": 0, "mode": "Train"}', "mode='Train'; expected one of train, eval"),
    ('{"length": 5, "reward": 0, "achievement_wake_up": null}', "achievement_wake_up=None; "
                                                                "expected a count"),
    ('{"length": 5, "reward": 0, "achievement_wake_up": "1"}', "achievement_wake_up='1'"),
])
def test_malformed_stats_lines_name_the_file_and_line(tmp_path, line, match):
    """Lines the scores cannot use are refused where they are read, naming the file and the
    line (they gave a KeyError or a TypeError deep in the report)."""
    path = tmp_path / "stats.jsonl"
    path.write_text('{"length": 1, "reward": 0}\n' + line + "\n")
    with pytest.raises(runlog.RunDirError, match=f"stats.jsonl:2: .*{re.escape(match)}"):
        runlog.read_stats(path)


def test_stats_survive_a_killed_writer_process(tmp_path):
    path = tmp_path / "stats.jsonl"
    script = textwrap.dedent(f"""
        import os, signal
        from mtd import runlog
        w = runlog.StatsWriter({str(path)!r})
        for i in range(50):
            w.write({{"length": i, "reward": 0.0}})
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=Path(__file__).parent.parent)
    assert proc.returncode == -9
    assert [l["length"] for l in runlog.read_stats(path)] == list(range(50))


def test_episode_tracker_scalars_match_metrics():
    rng = np.random.default_rng(4)
    recs = [synthetic_record(rng, np.full(K, 0.01 + 0.01 * (i > 30)), 150) for i in range(60)]
    lines = [runlog.episode_stats(r, None, TASKS, i, i) for i, r in enumerate(recs)]
    tracker = runlog.EpisodeTracker(TASKS, window=20)
    assert tracker.scalars() == {}
    for line in lines:
        tracker.add(line)
    sc = tracker.scalars()
    summ = [metrics.episode_summary(r) for r in recs]
    rolling, total = metrics.scores(summ[-20:]), metrics.scores(summ)
    for j, name in enumerate(TASKS):
        assert sc[f"success_rolling/{name}"] == pytest.approx(rolling["overall_rates"][j])
        assert sc[f"success_cumulative/{name}"] == pytest.approx(total["overall_rates"][j])
        assert sc[f"assigned_rolling/{name}"] == pytest.approx(rolling["assigned_rates"][j])
    assert sc["score/overall_rolling"] == pytest.approx(rolling["overall_score"])
    assert sc["score/assigned_rolling"] == pytest.approx(rolling["assigned_score"])
    assert sc["score/overall_cumulative"] == pytest.approx(total["overall_score"])
    assert sc["score/assigned_cumulative"] == pytest.approx(total["assigned_score"])
    assert sc["episode/length"] == pytest.approx(np.mean([s["length"] for s in summ[-20:]]))
    assert sc["episode/return"] == pytest.approx(np.mean([s["reward"] for s in summ[-20:]]),
                                                 abs=1e-3)
    assert sc["episodes"] == 60 and len(tracker) == 60
    assert tracker.scalars() == sc  # cached until the next add
    tracker.add(lines[0])
    assert tracker.scalars()["episodes"] == 61
    assert tracker.scalars()["score/overall_cumulative"] == pytest.approx(
        metrics.scores(summ + summ[:1])["overall_score"])
    assert all(isinstance(v, float) for v in sc.values())
    with pytest.raises(ValueError):
        runlog.EpisodeTracker(TASKS, window=0)


def test_a_resumed_runs_trackers_start_from_its_stored_episodes(tmp_path):
    """The driver's trackers on --resume: training from stats.jsonl, greedy evaluation from
    eval.jsonl (it started empty, so TensorBoard's eval_greedy curves restarted at zero)."""
    write_synthetic_run(tmp_path, "cpa", 0, 12, eval_episodes=5, finished=None)
    train = runlog.EpisodeTracker.from_file(tmp_path / runlog.STATS, "train", TASKS)
    evals = runlog.EpisodeTracker.from_file(tmp_path / runlog.EVAL_STATS, "eval", TASKS)
    assert len(train) == 12 and len(evals) == 5
    direct = runlog.EpisodeTracker(TASKS)
    for line in runlog.read_stats(tmp_path / runlog.EVAL_STATS):
        direct.add(line)
    assert evals.scalars() == direct.scalars() and evals.scalars() != train.scalars()
    assert len(runlog.EpisodeTracker.from_file(tmp_path / "none.jsonl", "eval", TASKS)) == 0


def test_run_info_and_summary_files(tmp_path):
    from mtd.config import load_config

    run = tmp_path / "run"
    assert not runlog.is_run_dir(run)
    with pytest.raises(runlog.RunDirError, match="not a run directory"):
        runlog.read_run_info(run)
    cfg = load_config("test")
    info = runlog.make_run_info("cpa", 3, cfg, "test", 3000, TASKS)
    runlog.write_run_info(run, info)
    assert runlog.is_run_dir(run)
    assert (run / runlog.RUN_INFO).stat().st_mode & 0o777 == 0o644  # readable by others
    back = runlog.read_run_info(run)
    assert back["strategy"] == "cpa" and back["seed"] == 3 and back["steps"] == 3000
    assert back["config"]["run"]["train_every"] == cfg.run.train_every
    assert back["task_names"] == list(TASKS) and back["created"]
    with pytest.raises(ValueError, match="lacks"):
        runlog.write_run_info(run, {"strategy": "nr"})
    assert runlog.read_summary(run) is None

    s = runlog.write_summary(run, strategy="cpa", seed=3, config=cfg, env_steps=0, updates=0,
                             train_ratio_achieved=float("nan"), finished=False, wall_time_s=0.5)
    assert s["episodes"] == 0 and s["overall_score"] is None
    assert s["train_ratio_achieved"] is None  # NaN is stored as null (strict JSON)

    rng = np.random.default_rng(5)
    recs = [synthetic_record(rng, np.full(K, 0.02), 100) for _ in range(12)]
    with runlog.StatsWriter(run / runlog.STATS) as w:
        for i, r in enumerate(recs):
            w.write(runlog.episode_stats(r, None, TASKS, 100 * (i + 1), i))
    with runlog.StatsWriter(run / runlog.EVAL_STATS) as w:
        w.write(runlog.episode_stats(recs[0], None, TASKS, 1200, 11, mode="eval"))
    s = runlog.write_summary(run, strategy="cpa", seed=3, config=cfg, env_steps=1234,
                             updates=70, train_ratio_achieved=0.1, finished=True,
                             wall_time_s=9.5, fps=130.0)
    read = runlog.read_summary(run)
    assert read == json.loads(json.dumps(s))
    for key in runlog.SUMMARY_KEYS:
        assert key in read, key
    want = metrics.scores(metrics.episode_summary(r) for r in recs)
    assert read["episodes"] == 12 and read["finished"] is True and read["fps"] == 130.0
    assert read["overall_score"] == pytest.approx(want["overall_score"])
    assert read["assigned_score"] == pytest.approx(want["assigned_score"])
    assert read["overall_rates"]["wake_up"] == pytest.approx(
        want["overall_rates"][TASKS.index("wake_up")])
    assert set(read["assigned_rates"]) == set(TASKS)
    assert read["train_ratio_target"] == pytest.approx(1 / cfg.run.train_every)
    assert read["eval"]["episodes"] == 1
    s = runlog.write_summary(run, strategy="cpa", seed=3, config=cfg, env_steps=1234,
                             updates=70, train_ratio_achieved=0.1, finished=True,
                             wall_time_s=9.5, steps=600)
    assert s["episodes"] == 6  # env_step cut
    assert not [p for p in os.listdir(run) if p.endswith(".tmp")]


def test_atomic_write_never_leaves_a_torn_file(tmp_path, monkeypatch):
    path = tmp_path / "summary.json"
    runlog.atomic_write_json(path, {"a": 1})

    def boom(*args):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        runlog.atomic_write_json(path, {"a": 2})
    assert json.loads(path.read_text()) == {"a": 1}
    assert os.listdir(tmp_path) == ["summary.json"]
    path.write_text("{torn")
    with pytest.raises(runlog.RunDirError, match="not valid JSON"):
        runlog.read_summary(tmp_path)


def test_atomic_write_that_fails_early_closes_its_file(tmp_path, monkeypatch):
    from mtd import atomic

    path = tmp_path / "state.json"
    atomic.atomic_write_bytes(path, b"old")
    open_fds = len(os.listdir("/proc/self/fd"))

    def refuse(*args):
        raise PermissionError("fchmod refused")

    monkeypatch.setattr(os, "fchmod", refuse)
    for _ in range(3):
        with pytest.raises(PermissionError):
            atomic.atomic_write_bytes(path, b"new")
    assert len(os.listdir("/proc/self/fd")) == open_fds  # no descriptor left open
    assert path.read_bytes() == b"old" and os.listdir(tmp_path) == ["state.json"]


def test_new_directories_are_fsynced_into_their_parents(tmp_path, monkeypatch):
    """A file written into directories that did not exist survives a crash only if each new
    directory's entry is made durable too: make_dirs fsyncs every parent it adds to."""
    from mtd import atomic

    synced = []
    real = atomic.fsync_dir
    monkeypatch.setattr(atomic, "fsync_dir", lambda d: (synced.append(Path(d)), real(d)))
    (tmp_path / "a").mkdir()
    atomic.atomic_write_bytes(tmp_path / "a" / "b" / "c" / "f.bin", b"x")
    assert synced == [tmp_path / "a", tmp_path / "a" / "b", tmp_path / "a" / "b" / "c"]
    assert (tmp_path / "a" / "b" / "c" / "f.bin").read_bytes() == b"x"
    synced.clear()
    atomic.make_dirs(tmp_path / "a" / "b")  # nothing new: nothing to sync
    assert synced == []


def test_stats_lines_without_a_mode_count_as_training_episodes():
    """RL5: filter_stats docstring: lines without a mode (Crafter's own stats.jsonl) count as
    train."""
    lines = [{"length": 5, "reward": 0.0, "env_step": 10},
             {"length": 6, "reward": 0.0, "env_step": 20, "mode": "eval"}]
    assert runlog.filter_stats(lines) == [lines[0]]
    assert runlog.filter_stats(lines, mode="eval") == [lines[1]]
    assert runlog.filter_stats(lines, mode=None) == lines


def test_crafter_lines_count_an_achievement_unlocked_once_as_completed():
    """RL6: summaries_from_stats docstring: without assignment information a task is
    completed when its achievement count is at least 1."""
    line = {"length": 5, "reward": 1.0, "achievement_a": 1, "achievement_b": 0,
            "achievement_c": 3}
    (s,) = runlog.summaries_from_stats([line], ["a", "b", "c"])
    assert s["completed"].tolist() == [True, False, True]
    assert not s["assigned"].any() and not s["completed_while_assigned"].any()


def test_summary_cuts_the_evaluation_episodes_at_the_step_budget_too(tmp_path):
    """RL8: write_summary(steps=...) scores eval.jsonl over the same cut as stats.jsonl, as
    mtd.report does (report.py reads both with filter_stats(..., steps))."""
    names = ["a", "b"]
    base = {"length": 5, "reward": 0.0, "achievement_a": 0, "achievement_b": 0,
            "assigned": [], "completed": [], "completed_while_assigned": []}
    run = tmp_path / "run"
    run.mkdir()
    for fname, mode in ((runlog.STATS, "train"), (runlog.EVAL_STATS, "eval")):
        with runlog.StatsWriter(run / fname) as w:
            w.write({**base, "env_step": 50, "mode": mode})
            w.write({**base, "env_step": 500, "mode": mode, "completed": ["a"]})
    s = runlog.write_summary(run, strategy="nr", seed=0, config={"run": {"train_every": 5}},
                             env_steps=500, updates=10, train_ratio_achieved=0.2,
                             finished=True, wall_time_s=1.0, task_names=names, steps=100)
    assert s["episodes"] == 1
    assert s["eval"]["episodes"] == 1 and s["eval"]["overall_rates"] == {"a": 0.0, "b": 0.0}
    assert json.loads((run / runlog.SUMMARY).read_text())["eval"]["episodes"] == 1


def test_atomic_write_fsyncs_the_file_before_the_rename(tmp_path, monkeypatch):
    """T1: the data is fsynced before os.replace (a rename of unsynced data can leave an
    empty file after a crash)."""
    import stat

    from mtd import atomic

    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append("file" if stat.S_ISREG(os.fstat(fd).st_mode) else "dir")
        real_fsync(fd)

    def replace(src, dst):
        events.append("replace")
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    atomic.atomic_write_bytes(tmp_path / "f.bin", b"data")
    assert events.index("file") < events.index("replace")
    assert (tmp_path / "f.bin").read_bytes() == b"data"


def test_atomic_write_names_its_temp_file_for_the_stale_file_scan(tmp_path, monkeypatch):
    """T3: the temporary file is a hidden ``.<name>.*.tmp`` beside the target: the learner
    deletes what a killed save left by globbing ``.*.tmp`` (a visible name escaped it)."""
    from mtd import atomic

    seen = []
    real = os.replace
    monkeypatch.setattr(os, "replace", lambda src, dst: (seen.append(Path(src)), real(src, dst)))
    atomic.atomic_write_bytes(tmp_path / "latest.ckpt", b"x")
    (tmp,) = seen
    assert tmp.parent == tmp_path and tmp.name.startswith(".latest.ckpt.")
    assert not list(tmp_path.glob(".*.tmp"))  # and none left after a write
    # what remove_stale_temps (the learner's and the driver's cleanup) takes: that name only
    (tmp_path / tmp.name).write_bytes(b"half")
    (tmp_path / ".notes.tmp").write_text("keep")  # a glob of .*.tmp took these
    (tmp_path / ".latest.ckpt.backup.tmp").write_text("keep")  # not mkstemp's 8 characters
    (tmp_path / ".latest.ckpt.old.tmp.d").write_text("keep")
    (tmp_path / ".learner.json.abcdefgh.tmp").mkdir()  # and a directory stopped the learner
    assert atomic.remove_stale_temps(tmp_path, ("latest.ckpt", "learner.json")) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        ".latest.ckpt.backup.tmp", ".latest.ckpt.old.tmp.d", ".learner.json.abcdefgh.tmp",
        ".notes.tmp", "latest.ckpt"]
    assert atomic.remove_stale_temps(tmp_path / "missing", ("latest.ckpt",)) == 0


def test_a_failed_stats_write_leaves_no_part_line_to_glue_the_next_to(tmp_path, monkeypatch):
    """A line written in part before a full disk stayed: the next line of the same writer
    was glued to it and read_stats refused the whole file (no resume, no report)."""
    path = tmp_path / "stats.jsonl"
    with runlog.StatsWriter(path) as w:
        w.write({"length": 1, "reward": 0.0})
        real = os.write
        calls = []

        def write(fd, data):
            calls.append(1)
            if len(calls) == 1:
                return real(fd, bytes(data[:7]))  # a part, then the disk is full
            raise OSError(28, "No space left on device")

        monkeypatch.setattr(os, "write", write)
        with pytest.raises(OSError, match="No space left"):
            w.write({"length": 2, "reward": 0.0})
        monkeypatch.setattr(os, "write", real)
        w.write({"length": 3, "reward": 0.0})
    assert [line["length"] for line in runlog.read_stats(path)] == [1, 3]


def test_run_files_of_bad_utf8_or_huge_numbers_are_run_dir_errors(tmp_path):
    """Bad UTF-8 in run.json raised UnicodeDecodeError naming no file, past every caller's
    check; an integer beyond float's range in a stats line raised OverflowError through the
    report and the resume."""
    (tmp_path / "run.json").write_bytes(b'{"strategy": "\xff"}')
    with pytest.raises(runlog.RunDirError, match="run.json: not valid JSON"):
        runlog.read_run_info(tmp_path)
    stats = tmp_path / "stats.jsonl"
    stats.write_text(json.dumps({"length": 10**400, "reward": 0.0}) + "\n")
    with pytest.raises(runlog.RunDirError, match="stats.jsonl:1:"):
        runlog.read_stats(stats)


def test_a_line_naming_an_unknown_task_is_named_by_file_and_line(tmp_path):
    """It said 'stats line of episode 3' (counted after the mode and step filters, so not the
    line) without the file, and a resumed run's tracker always said 'episode 1'."""
    import json

    from mtd import report

    write_synthetic_run(tmp_path / "r", "cpa", 0, 5, eval_episodes=0)
    path = tmp_path / "r" / runlog.STATS
    lines = path.read_text().splitlines()
    second = json.loads(lines[1])
    second["mode"] = "eval"
    lines[1] = json.dumps(second)
    fourth = json.loads(lines[3])
    fourth["completed"] = fourth.get("completed", []) + ["wake_upp"]
    lines[3] = json.dumps(fourth)
    path.write_text("\n".join(lines) + "\n")
    want = f"{path}:4: stats line names task 'wake_upp' in completed, not one of the run's 22"
    with pytest.raises(runlog.RunDirError, match=re.escape(want)):
        report.load_run(tmp_path / "r")
    with pytest.raises(runlog.RunDirError, match=re.escape(want)):
        runlog.EpisodeTracker.from_file(path, "train", TASKS)
    assert len(runlog.read_stats(path)) == 5  # without the run's names: no check


@pytest.mark.parametrize("key,value", [("env_steps", "12"), ("finished", "yes"),
                                       ("overall_score", "high"), ("error", 3),
                                       ("env_steps", True), ("env_steps", -5)])
def test_a_summary_value_of_the_wrong_kind_is_named(tmp_path, key, value):
    """A hand-edited summary.json gave a format error or a TypeError deep in the report."""
    import json

    write_synthetic_run(tmp_path / "r", "cpa", 0, 3)
    path = tmp_path / "r" / runlog.SUMMARY
    summary = json.loads(path.read_text())
    path.write_text(json.dumps({**summary, key: value}))
    with pytest.raises(runlog.RunDirError, match=re.escape(f"summary.json's {key} is {value!r}")):
        runlog.read_summary(tmp_path / "r")
    path.write_text(json.dumps(summary))
    assert runlog.read_summary(tmp_path / "r")["strategy"] == "cpa"
