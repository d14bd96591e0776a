"""mtd.sweep with a fake launcher that writes run directories in the mtd.runlog format."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from mtd import runlog, sweep
from mtd.config import load_config
from ray_helpers import kill_processes_with

ROOT = Path(__file__).resolve().parent.parent
TESTS = Path(__file__).resolve().parent

FAKE_LAUNCH = textwrap.dedent("""
    # A stand-in for `python -m mtd.launch`: same CLI, writes a run directory.
    import argparse, json, os, signal, sys, time
    sys.path.insert(0, {tests!r})
    import numpy as np
    from mtd import runlog
    from mtd.config import config_to_dict, load_config
    from mtd.tasks import TASKS
    from test_runlog import strategy_rates, synthetic_record

    p = argparse.ArgumentParser()
    for name in ("--strategy", "--config", "--logdir", "--address", "--resume"):
        p.add_argument(name)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int)
    p.add_argument("--set", action="append", default=[])
    a = p.parse_args()
    run = a.resume or a.logdir
    name = os.path.basename(run)
    calls = os.environ["FAKE_CALLS"]
    def note(**kw):
        with open(calls, "a") as f:
            f.write(json.dumps({{"name": name, "pid": os.getpid(), "t": time.time(), **kw}}) + "\\n")
    note(event="start", argv=sys.argv[1:], ray_address=os.environ.get("RAY_ADDRESS"))
    if a.resume:
        info = runlog.read_run_info(run)
    else:
        cfg = load_config(a.config, a.set)
        info = runlog.make_run_info(a.strategy, a.seed, cfg, a.config, a.steps, TASKS)
        runlog.write_run_info(run, info)
    lines = runlog.read_stats(os.path.join(run, runlog.STATS))
    step = lines[-1]["env_step"] if lines else 0
    rng = np.random.default_rng([info["seed"], len(lines)])
    p_task = strategy_rates(info["strategy"])

    def summary(finished):
        runlog.write_summary(run, strategy=info["strategy"], seed=info["seed"],
                             config=info["config"], env_steps=step, updates=step // 5,
                             train_ratio_achieved=0.2, finished=finished, wall_time_s=0.1)

    def on_term(signum, frame):
        summary(False)
        note(event="sigterm")
        sys.exit(0)
    signal.signal(signal.SIGTERM, on_term)
    fail = name in os.environ.get("FAKE_FAIL", "").split(",") and not a.resume
    with runlog.StatsWriter(os.path.join(run, runlog.STATS)) as w:
        while step < info["steps"]:
            rec = synthetic_record(rng, p_task, 150, p_death=0.01)
            step = min(step + len(rec["is_first"]) - 1, info["steps"])
            w.write(runlog.episode_stats(rec, None, TASKS, step, 0))
            if fail and step > info["steps"] // 2:
                note(event="fail")
                sys.exit(3)
    note(event="sleeping")  # its SIGTERM handler is in place
    time.sleep(float(os.environ.get("FAKE_SLEEP", "0")))
    summary(True)
    note(event="end")
""")


@pytest.fixture
def fake(tmp_path, monkeypatch):
    script = tmp_path / "fake_launch.py"
    script.write_text(FAKE_LAUNCH.format(tests=str(TESTS)))
    calls = tmp_path / "calls.jsonl"
    monkeypatch.setenv("FAKE_CALLS", str(calls))
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.delenv("FAKE_FAIL", raising=False)
    monkeypatch.delenv("FAKE_SLEEP", raising=False)

    def read_calls():
        if not calls.exists():
            return []
        return [json.loads(line) for line in calls.read_text().splitlines() if line]

    yield [sys.executable, str(script)], read_calls
    # a failed test may leave a sweep (its --logdir) or fake runs (their own sessions, which
    # outlive pytest) going: everything that names this test's folder goes
    kill_processes_with(str(tmp_path))


def quiet(*args):
    pass


def test_sweep_runs_every_strategy_and_seed_and_writes_the_report(tmp_path, fake):
    launch, calls = fake
    logdir = tmp_path / "sweep"
    lines = []
    rc = sweep.run_sweep("nr,CPA,ac", 2, 3000, config="test", logdir=logdir, parallel=2,
                         overrides=["replay.batch=4"], launch_cmd=launch,
                         address="10.0.0.1:6379", poll_s=0.05, log=lines.append)
    assert rc == 0
    # Seed-major order and canonical names.
    launched = [line.split("] ")[1].split(":")[0] for line in lines if line.startswith("[")]
    assert launched == ["nr-seed0", "cpa-seed0", "ac-seed0", "nr-seed1", "cpa-seed1",
                        "ac-seed1"]
    assert "6/6 runs finished, 0 failed" in lines[-2]
    starts = [c for c in calls() if c["event"] == "start"]
    assert sorted(c["name"] for c in starts) == sorted(
        f"{s}-seed{n}" for s in ("nr", "cpa", "ac") for n in (0, 1))
    first = next(c for c in starts if c["name"] == "cpa-seed1")
    assert first["argv"] == ["--strategy", "cpa", "--seed", "1", "--steps", "3000",
                             "--config", "test", "--logdir", str(logdir / "cpa-seed1"),
                             "--set", "replay.batch=4", "--address", "10.0.0.1:6379"]
    for s in ("nr", "cpa", "ac"):
        for n in (0, 1):
            summary = runlog.read_summary(logdir / f"{s}-seed{n}")
            assert summary["finished"] and summary["env_steps"] == 3000
            assert (logdir / "logs" / f"{s}-seed{n}.log").is_file()
    data = json.loads((logdir / "report" / "report.json").read_text())
    assert set(data["strategies"]) == {"nr", "cpa", "ac"} and data["steps"] == 3000
    assert all(v["runs"] == 2 for v in data["strategies"].values())
    assert (logdir / "report" / "report.md").is_file()
    manifest = json.loads((logdir / "sweep.json").read_text())
    assert {r["result"] for r in manifest["runs"]} == {"finished"}


def test_parallel_limit_is_held(tmp_path, fake, monkeypatch):
    launch, calls = fake
    monkeypatch.setenv("FAKE_SLEEP", "0.6")
    rc = sweep.run_sweep("nr,fc", 2, 1000, config="test", logdir=tmp_path / "s", parallel=2,
                         launch_cmd=launch, report=False, poll_s=0.05, log=quiet)
    assert rc == 0
    events = sorted((c["t"], +1 if c["event"] == "start" else -1) for c in calls()
                    if c["event"] in ("start", "end"))  # not "sleeping" and the like
    live = peak = 0
    for _, d in events:
        live += d
        peak = max(peak, live)
    assert peak == 2  # two at a time, never three (no duration asserted: a loaded machine)


def test_sweep_resumes_unfinished_runs_and_skips_finished_ones(tmp_path, fake, monkeypatch):
    launch, calls = fake
    logdir = tmp_path / "s"
    monkeypatch.setenv("FAKE_FAIL", "fc-seed0")
    lines = []
    rc = sweep.run_sweep("nr,fc", 1, 3000, config="test", logdir=logdir, parallel=2,
                         launch_cmd=launch, poll_s=0.05, log=lines.append)
    assert rc == 1
    assert any("fc-seed0: FAILED (exit 3)" in line for line in lines)
    assert runlog.is_run_dir(logdir / "fc-seed0") and runlog.read_summary(logdir / "fc-seed0") \
        is None
    half = runlog.read_stats(logdir / "fc-seed0" / runlog.STATS)
    assert 1500 < half[-1]["env_step"] < 3000
    assert (logdir / "report" / "report.md").is_file()  # a report of what there is

    monkeypatch.delenv("FAKE_FAIL")
    n_before = len(calls())
    rc = sweep.run_sweep("nr,fc", 1, 3000, config="test", logdir=logdir, parallel=2,
                         launch_cmd=launch, poll_s=0.05, log=quiet)
    assert rc == 0
    new = [c for c in calls()[n_before:] if c["event"] == "start"]
    assert [(c["name"], c["argv"]) for c in new] == [
        ("fc-seed0", ["--resume", str(logdir / "fc-seed0")])]
    stats = runlog.read_stats(logdir / "fc-seed0" / runlog.STATS)
    assert stats[: len(half)] == half and stats[-1]["env_step"] == 3000
    assert runlog.read_summary(logdir / "fc-seed0")["finished"]


def test_a_directory_holding_another_run_stops_the_sweep_before_it_starts(tmp_path, fake):
    launch, calls = fake
    logdir = tmp_path / "s"
    assert sweep.run_sweep("cpa", 1, 1000, config="test", logdir=logdir, parallel=1,
                           launch_cmd=launch, report=False, poll_s=0.05, log=quiet) == 0
    n = len(calls())
    with pytest.raises(sweep.SweepError, match=r"holds a different run \(steps 1000 \(asked "
                                               r"2000\)\); use another --logdir"):
        sweep.run_sweep("cpa,nr", 1, 2000, config="test", logdir=logdir, launch_cmd=launch,
                        log=quiet)
    with pytest.raises(sweep.SweepError, match=r"replay.batch=8 \(asked 4\)"):
        sweep.run_sweep("cpa", 1, 1000, config="test", logdir=logdir, launch_cmd=launch,
                        overrides=["replay.batch=4"], log=quiet)
    # the whole stored config counts, not only this invocation's --set: a run made with an
    # override the sweep no longer passes (or an edited YAML of the same name) differs too
    info = runlog.read_run_info(logdir / "cpa-seed0")
    info["config"]["run"]["train_every"] = 7
    runlog.write_run_info(logdir / "cpa-seed0", info)
    with pytest.raises(sweep.SweepError, match=r"run.train_every=7 \(asked 10\)"):
        sweep.run_sweep("cpa", 1, 1000, config="test", logdir=logdir, launch_cmd=launch,
                        log=quiet)
    info["config"]["run"]["train_every"] = load_config("test").run.train_every
    runlog.write_run_info(logdir / "cpa-seed0", info)
    # how a run executes is not another run: a sweep started without run.shard_resource goes
    # on with it (it said "holds a different run"), and the resume is given it
    spec = sweep.RunSpec("cpa", 0, logdir / "cpa-seed0", "resume")
    cmd = sweep.launch_command(spec, ["launch"], 1000, "test", None,
                               ["run.shard_resource=replay", "run.device=cpu"])
    assert cmd == ["launch", "--resume", str(logdir / "cpa-seed0"), "--set",
                   "run.shard_resource=replay", "--set", "run.device=cpu"]
    assert sweep._differences(info, spec, 1000, "test", {
        "run": {"shard_resource": "replay", "device": "cpu", "learner_threads": 3}}) == []
    # the config by name: its preset file is the same config, another preset is not
    from mtd.config import CONFIG_DIR

    assert sweep.run_sweep("cpa", 1, 1000, config=str(CONFIG_DIR / "test.yaml"), logdir=logdir,
                           launch_cmd=launch, dry_run=True, log=quiet) == 0
    with pytest.raises(sweep.SweepError, match=r"config test \(asked laptop\)"):
        sweep.run_sweep("cpa", 1, 1000, config="laptop", logdir=logdir, launch_cmd=launch,
                        overrides=["replay.prefill=100"], log=quiet)
    (logdir / "nr-seed0").mkdir()
    (logdir / "nr-seed0" / "notes.txt").write_text("mine")
    with pytest.raises(sweep.SweepError, match="not a run directory"):
        sweep.run_sweep("cpa,nr", 1, 1000, config="test", logdir=logdir, launch_cmd=launch,
                        log=quiet)
    assert len(calls()) == n  # nothing was launched
    (logdir / "nr-seed0" / "notes.txt").unlink()  # an empty directory counts as not started
    lines = []
    assert sweep.run_sweep("cpa,nr", 1, 1000, config="test", logdir=logdir, parallel=1,
                           launch_cmd=launch, dry_run=True, log=lines.append) == 0
    assert "cpa-seed0: done" in lines[1] and "nr-seed0: new: " in lines[2]
    assert len(calls()) == n


def run_cli(*args, env=None, **kw):
    return subprocess.run([sys.executable, "-m", "mtd.sweep", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=60,
                          env={**os.environ, **(env or {})}, **kw)


@pytest.mark.parametrize("args, message", [
    (["--strategies", "nr,bogus"], "unknown strategy 'bogus'"),
    (["--steps", "0"], "--steps must be positive"),
    (["--steps", "500"], "--steps 500 must be at least 510: the prefill of 500 env steps"),
    (["--seeds", "0"], "--seeds must be at least 1"),
    (["--first-seed", "-1"], "seeds must be in [0, 2**32) (--first-seed and --seeds), got -1"),
    (["--first-seed", str(2**32 - 1), "--seeds", "2"], f"got {2**32}"),
    (["--parallel", "0"], "--parallel must be at least 1"),
    (["--set", "replay.bach=4"], "unknown config key 'replay.bach'"),
    (["--set", "replay.batch=four"], "expects int"),
    (["--config", "nosuch"], "unknown config 'nosuch'"),
])
def test_bad_input_is_one_line_exit_2_and_creates_nothing(tmp_path, args, message):
    logdir = tmp_path / "s"
    proc = run_cli("--logdir", logdir, "--config", "test", *args,
                   env={"MTD_SWEEP_LAUNCH": "false"})
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr and proc.stderr.count("\n") == 1, proc.stderr
    assert not logdir.exists()


def _sweep_with_two_sleeping_runs(launch, calls, logdir, **env):
    """``mtd.sweep`` of nr and fc (one seed, both at once) on the fake launcher, returned once
    both runs have reached their sleep (with their SIGTERM handlers in place). ``env`` adds
    variables; a value of None removes one."""
    env = {**os.environ, "MTD_SWEEP_LAUNCH": " ".join(launch), "FAKE_SLEEP": "30", **env}
    proc = subprocess.Popen(
        [sys.executable, "-m", "mtd.sweep", "--strategies", "nr,fc", "--seeds", "1",
         "--steps", "1000", "--config", "test", "--logdir", str(logdir), "--parallel", "2",
         "--no-report"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True, env={k: v for k, v in env.items() if v is not None})
    deadline = time.monotonic() + 30
    while len([c for c in calls() if c["event"] == "sleeping"]) < 2:
        assert time.monotonic() < deadline and proc.poll() is None, proc.stdout.read()
        time.sleep(0.05)
    return proc


def _both_runs_stopped_cleanly(calls, logdir):
    assert sorted(c["name"] for c in calls() if c["event"] == "sigterm") == ["fc-seed0",
                                                                             "nr-seed0"]
    for name in ("fc-seed0", "nr-seed0"):
        assert runlog.read_summary(logdir / name)["finished"] is False


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_cli_uses_the_launch_env_var_and_forwards_sigterm(tmp_path, fake, sig):
    """SIGTERM or SIGHUP (an ssh session closing) stops the runs cleanly; before, SIGHUP
    killed the sweep and left its runs going in their own sessions."""
    launch, calls = fake
    logdir = tmp_path / "s"
    proc = _sweep_with_two_sleeping_runs(launch, calls, logdir)
    proc.send_signal(sig)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 128 + sig, out
    assert "stopping 2 run(s)" in out
    _both_runs_stopped_cleanly(calls, logdir)
    proc = run_cli("--strategies", "nr,fc", "--seeds", "1", "--steps", "1000", "--config",
                   "test", "--logdir", logdir, "--dry-run",
                   env={"MTD_SWEEP_LAUNCH": " ".join(launch)})
    assert proc.returncode == 0 and proc.stdout.count(": resume: ") == 2, proc.stdout
    assert f"--resume {logdir / 'nr-seed0'}" in proc.stdout


@pytest.mark.parametrize("buffered", [False, True])
def test_a_hangup_that_takes_the_output_with_it_still_stops_the_runs(tmp_path, fake, buffered):
    """A closed ssh terminal: SIGHUP, and every later write fails (EIO on a tty, EPIPE on
    this closed pipe). Unbuffered (a tty is line-buffered), the sweep's first log line after
    the signal raised and ended it before it passed SIGTERM on, leaving its runs going in
    their own sessions; buffered, the failed flush at exit made the status 120, not 129."""
    launch, calls = fake
    logdir = tmp_path / "s"
    proc = _sweep_with_two_sleeping_runs(launch, calls, logdir,
                                         PYTHONUNBUFFERED=None if buffered else "1")
    proc.stdout.close()  # the terminal goes away
    proc.send_signal(signal.SIGHUP)
    proc.wait(timeout=30)
    _both_runs_stopped_cleanly(calls, logdir)
    manifest = json.loads((logdir / "sweep.json").read_text())
    assert sorted(r["result"] for r in manifest["runs"]) == ["stopped", "stopped"]
    assert proc.returncode == 128 + signal.SIGHUP


def test_parallelism_from_cluster_resources_follows_the_config():
    paper = load_config("paper")
    need = sweep.run_resources(paper)
    per_run = paper.run.num_env_actors + paper.run.num_shards + paper.run.learner_cpus
    assert need["CPU"] == per_run and need["GPU"] == 1
    assert sweep.parallel_from_resources({"CPU": 4 * per_run + 1, "GPU": 8}, paper) == 4
    assert sweep.parallel_from_resources({"CPU": 100 * per_run, "GPU": 3}, paper) == 3
    assert sweep.parallel_from_resources({"CPU": 100 * per_run, "GPU": 3, "learner": 2},
                                         paper) == 2
    assert sweep.parallel_from_resources({"CPU": 2 * per_run}, paper) == 2  # CPU-only cluster
    assert sweep.parallel_from_resources({"CPU": 1}, paper) == 1


def test_strategies_are_read_with_the_replay_taxonomy():
    assert sweep.parse_strategies("nr, FC,cpa,cpa,PaFc+NaFc") == ["nr", "fc", "cpa",
                                                                   "NaFc+PaFc"]
    with pytest.raises(sweep.SweepError, match="unknown strategy"):
        sweep.parse_strategies("nr,xx")
    # The fallback for a checkout without mtd.replay reads the same names.
    assert sweep._fallback_strategy("CPA") == "cpa"
    assert sweep._fallback_strategy("PaFc+NaFc") == "NaFc+PaFc"
    with pytest.raises(sweep.SweepError, match="valid: names"):
        sweep._fallback_strategy("bogus")


def test_address_local_means_an_embedded_ray_per_run(tmp_path, fake, monkeypatch):
    launch, _ = fake
    monkeypatch.setattr(sweep, "_cluster_resources", lambda address: pytest.fail("connected"))
    lines = []
    assert sweep.run_sweep("nr", 1, 1000, config="test", logdir=tmp_path / "s",
                           address="local", launch_cmd=launch, dry_run=True,
                           log=lines.append) == 0
    assert "1 at a time" in lines[0] and lines[1].endswith("--address local")
    assert not (tmp_path / "s").exists()


def test_default_logdir_follows_mtd_launch(monkeypatch, tmp_path):
    """runs/sweep here; under $MTD_RUNS_DIR when set; under ~/mtd-runs in a Ray job, whose
    working directory Ray deletes later."""
    monkeypatch.delenv("MTD_RUNS_DIR", raising=False)
    monkeypatch.delenv("RAY_JOB_CONFIG_JSON_ENV_VAR", raising=False)
    assert sweep._default_logdir() == Path("runs/sweep")
    monkeypatch.setenv("RAY_JOB_CONFIG_JSON_ENV_VAR", "{}")
    assert sweep._default_logdir() == Path.home() / "mtd-runs" / "sweep"
    monkeypatch.setenv("MTD_RUNS_DIR", str(tmp_path))
    assert sweep._default_logdir() == tmp_path / "sweep"


def test_a_run_that_finished_just_before_the_stop_keeps_its_result(tmp_path, fake):
    """_stop looks first: a run whose process exited (finished) between the last poll and
    the signal is recorded as finished, not stopped."""
    launch, _ = fake
    logdir = tmp_path / "s"
    assert sweep.run_sweep("nr", 1, 1000, config="test", logdir=logdir, parallel=1,
                           launch_cmd=launch, report=False, poll_s=0.05, log=quiet) == 0
    spec = sweep.RunSpec("nr", 0, logdir / "nr-seed0")
    spec.proc = subprocess.Popen([sys.executable, "-c", "pass"])
    spec.proc.wait()
    spec.started = time.monotonic()
    running = [spec]
    sweep._stop(running, 5, logdir / "logs", quiet)
    assert spec.result == "finished" and running == []


def test_a_custom_set_without_pafc_is_warned_once_before_any_run(capsys):
    """Each run's launch warns in its own log; the sweep (a dry run too) said nothing."""
    from mtd.sweep import parse_strategies

    assert parse_strategies("cpa,NaFc,nafc") == ["cpa", "NaFc"]
    err = capsys.readouterr().err
    assert err.count("warning: custom strategy NaFc does not replay PaFc") == 1, err
    assert err.count("\n") == 1


def test_a_run_directory_holding_only_a_launch_lock_is_a_new_run(tmp_path):
    """S3 (run_state: a folder left by a launch that stopped before writing run.json, i.e.
    empty but for ``launch.lock``, is ``new``; anything else in it stops the sweep)."""
    from mtd.sweep import RunSpec, SweepError, run_state

    spec = RunSpec("cpa", 0, tmp_path / "cpa-seed0")
    spec.path.mkdir()
    assert run_state(spec, 1000, "test", {}) == "new"
    (spec.path / "launch.lock").write_text("")
    assert run_state(spec, 1000, "test", {}) == "new"
    (spec.path / "notes.txt").write_text("x")
    with pytest.raises(SweepError, match="not a run directory"):
        run_state(spec, 1000, "test", {})


def test_a_launch_that_exits_0_without_a_finished_summary_counts_as_failed(tmp_path):
    """S8 (_finish: "exited 0 without a finished summary.json" is a failure; only exit 0 with
    ``finished: true`` is finished)."""
    import types

    from test_runlog import write_synthetic_run

    from mtd.sweep import RunSpec, _finish

    lines = []
    for finished, want in ((None, "failed: exited 0"), (False, "failed: exited 0"),
                           (True, "finished")):
        spec = RunSpec("nr", 0, tmp_path / f"nr-{finished}")
        write_synthetic_run(spec.path, "nr", 0, 3, finished=finished)
        spec.proc = types.SimpleNamespace(returncode=0)
        _finish(spec, tmp_path / "logs", lines.append)
        assert spec.result.startswith(want), (finished, spec.result)


def test_a_run_stopped_by_a_signal_before_the_sweep_saw_it_is_stopped_not_failed(tmp_path):
    """``ray job stop`` signals the sweep and its runs; a run that got SIGTERM first exits 0
    with ``finished: false, stopped_by_signal: true``: that is a clean stop (the report says
    "stopped"), not a failure; with an ``error`` in its summary it stays a failure."""
    import types

    from test_runlog import write_synthetic_run

    from mtd import report
    from mtd.sweep import RunSpec, _finish

    lines = []
    for error, want in ((None, "stopped"), ("the learner died", "failed: exited 0")):
        spec = RunSpec("nr", 0, tmp_path / f"nr-{bool(error)}")
        write_synthetic_run(spec.path, "nr", 0, 3, finished=None)
        runlog.write_summary(spec.path, strategy="nr", seed=0,
                             config={"run": {"train_every": 5}}, env_steps=450, updates=90,
                             train_ratio_achieved=0.2, finished=False, wall_time_s=1.0,
                             stopped_by_signal=True, error=error)
        spec.proc, spec.started = types.SimpleNamespace(returncode=0), time.monotonic()
        _finish(spec, tmp_path / "logs", lines.append)
        assert spec.result == want if error is None else spec.result.startswith(want)
    assert "nr-False: stopped by a signal after 0m00s, 450 env steps; run the sweep again" in \
        lines[0], lines
    assert report.load_run(tmp_path / "nr-False").status == "stopped"


def test_a_logdir_in_the_way_or_unwritable_is_refused_before_any_run(tmp_path, fake,
                                                                     monkeypatch):
    """A file where --logdir (or a folder above it) should be: exit 2 with a line saying so,
    the dry run too (it planned every run as new); a --logdir it cannot write: the same,
    not a traceback; nothing started, the file untouched."""
    launch, calls = fake
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    for logdir in (blocker, blocker / "sweep"):
        for dry_run in (True, False):
            with pytest.raises(sweep.SweepError, match=f"{str(blocker)!r} is a file, not a "):
                sweep.run_sweep("nr", 1, 1000, config="test", logdir=logdir, parallel=1,
                                launch_cmd=launch, dry_run=dry_run, log=quiet)

    def denied(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(sweep, "_write_manifest", denied)
    with pytest.raises(sweep.SweepError, match="cannot write there: Permission denied"):
        sweep.run_sweep("nr", 1, 1000, config="test", logdir=tmp_path / "s", parallel=1,
                        launch_cmd=launch, log=quiet)
    assert calls() == [] and blocker.read_text() == "x"


def test_a_report_that_cannot_be_written_leaves_the_sweeps_result(tmp_path):
    """write_report's OSError (here report.md is a folder) is logged as "report failed"; the
    sweep's exit status stays its runs' (it ended in a traceback)."""
    from test_runlog import write_synthetic_run

    spec = sweep.RunSpec("nr", 0, tmp_path / "nr-seed0")
    write_synthetic_run(spec.path, "nr", 0, 3)
    (tmp_path / "report" / "report.md").mkdir(parents=True)
    lines = []
    sweep._report([spec], tmp_path, 1000, lines.append)
    assert len(lines) == 1 and lines[0].startswith("sweep: report failed: "), lines


def test_the_sweeps_report_warnings_are_logged(tmp_path):
    """A run that failed early counts as a seed in the sweep's report: report.md said so
    and the sweep's own output did not."""
    from test_runlog import write_synthetic_run

    specs = [sweep.RunSpec("nr", seed, tmp_path / f"nr-seed{seed}") for seed in (0, 1)]
    for spec in specs:
        write_synthetic_run(spec.path, "nr", spec.seed, 3, steps=100_000,
                            finished=spec.seed == 0)
    lines = []
    sweep._report(specs, tmp_path, 100_000, lines.append)
    assert lines[0].startswith("sweep: report warning: runs nr-seed1 (0 % of 100,000) have "
                               "not covered the budget"), lines
    assert len(lines) == 2 and lines[1].startswith("sweep: report in ")


@pytest.mark.parametrize("key,value,match", [
    ("seed", "x", "run.json's seed is 'x', not an integer"),
    ("steps", None, "run.json's steps is None, not an integer"),
    ("config", [1], "run.json's config is [1], not a mapping"),
    ("strategy", "bogus", "run.json's strategy 'bogus' is not one"),
])
def test_a_run_json_with_wrong_values_stops_the_sweep_with_its_error(tmp_path, key, value,
                                                                       match):
    """They raised ValueError, TypeError and AttributeError tracebacks (exit 1)."""
    import json

    import re

    from mtd.config import load_config
    from mtd.sweep import RunSpec, SweepError, run_state

    spec = RunSpec("cpa", 0, tmp_path / "cpa-seed0")
    runlog.write_run_info(spec.path, runlog.make_run_info("cpa", 0, load_config("test"), "test",
                                                          1000))
    info = json.loads((spec.path / "run.json").read_text())
    (spec.path / "run.json").write_text(json.dumps({**info, key: value}))
    with pytest.raises(SweepError, match=re.escape(match)):
        run_state(spec, 1000, "test", {})


def test_a_run_that_cannot_start_fails_alone_and_the_others_stay_supervised(tmp_path, fake):
    """A log file that cannot be opened (a full disk; a folder in its place here) raised out
    of run_sweep: a traceback, no sweep.json result, and the runs already started went on
    unsupervised in their own sessions."""
    launch, calls = fake
    logdir = tmp_path / "s"
    (logdir / "logs" / "cpa-seed0.log").mkdir(parents=True)
    lines = []
    rc = sweep.run_sweep("nr,cpa", 1, 1000, config="test", logdir=logdir, parallel=2,
                         launch_cmd=launch, report=False, poll_s=0.05, log=lines.append)
    assert rc == 1
    assert any("cpa-seed0: failed: cannot start: Is a directory" in line for line in lines)
    results = {r["name"]: r["result"] for r in json.loads((logdir / "sweep.json").read_text())
               ["runs"]}
    assert results == {"nr-seed0": "finished",
                       "cpa-seed0": "failed: cannot start: Is a directory"}, results
    assert [c["name"] for c in calls() if c["event"] == "end"] == ["nr-seed0"]


def test_an_error_of_the_sweep_itself_stops_its_runs(tmp_path, fake, monkeypatch):
    """Any error escaping the supervision loop stops the runs it started (own sessions, which
    would outlive the sweep) and writes sweep.json before it propagates."""
    launch, calls = fake
    monkeypatch.setenv("FAKE_SLEEP", "60")
    logdir = tmp_path / "s"
    real = sweep.launch_command

    def fail_on_the_second_run(spec, *args):
        if spec.name == "fc-seed0":
            deadline = time.monotonic() + 60  # the first run is up, its handler in place
            while time.monotonic() < deadline and not any(
                    c["event"] == "sleeping" for c in calls()):
                time.sleep(0.1)
            raise RuntimeError("sweep bug")
        return real(spec, *args)

    monkeypatch.setattr(sweep, "launch_command", fail_on_the_second_run)
    with pytest.raises(RuntimeError, match="sweep bug"):
        sweep.run_sweep("nr,fc", 1, 1000, config="test", logdir=logdir, parallel=2,
                        launch_cmd=launch, report=False, poll_s=0.05, log=quiet,
                        stop_timeout_s=30)
    assert [c["name"] for c in calls() if c["event"] == "sigterm"] == ["nr-seed0"]
    results = {r["name"]: r["result"] for r in json.loads((logdir / "sweep.json").read_text())
               ["runs"]}
    assert results["nr-seed0"] == "stopped", results  # rewritten after the stop
