"""Bad input to mtd.launch: one line, exit status 2, nothing started, no run directory."""

import os
import socket
import subprocess
import sys

import pytest
import torch

from mtd import launch, runlog


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def clean_env(monkeypatch, tmp_path):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setenv("MTD_RUNS_DIR", str(tmp_path / "runs"))
    return tmp_path


CASES = [
    (["--strategy", "bogus"], "unknown strategy|valid"),
    (["--strategy", "PaFc+XyZz"], "XyZz"),
    (["--strategy", " "], "strategy ' ' is empty: it replays no window"),  # failed after prefill
    (["--config", "test"], "--strategy is required"),
    (["--strategy", "cpa", "--set", "model.dter=3"], "did you mean model.deter"),
    (["--strategy", "cpa", "--set", "replay.batch=many"], "'replay.batch' expects int"),
    (["--strategy", "cpa", "--config", "nope"], "unknown config 'nope'"),
    (["--strategy", "cpa", "--steps", "0"], "--steps must be a positive"),
    (["--strategy", "cpa", "--steps", "-5"], "--steps must be a positive"),
    (["--strategy", "cpa", "--config", "test", "--steps", "100"],
     "--steps 100 must be at least 510: the prefill of 500 env steps"),
    # past the prefill but short of one train_every: the run ended with no update at all
    (["--strategy", "cpa", "--config", "test", "--steps", "505"],
     r"--steps 505 must be at least 510: .* and one run.train_every \(10\), for the learner"),
    (["--strategy", "cpa", "--address", "127.0.0.1:PORT"], "no Ray cluster at"),
    (["--strategy", "cpa", "--address", "nonsense"], "is not host:port"),
    (["--strategy", "cpa", "--seed", "-1"], r"--seed must be an integer in \[0, 2\*\*32\)"),
    (["--strategy", "cpa", "--seed", str(2**32)], r"--seed must be an integer in \[0, 2\*\*32\)"),
    (["--strategy", "cpa", "--set", "behavior.horizon=1"], "'behavior.horizon' must be >= 2"),
    (["--strategy", "cpa", "--config", "tiny", "--set", "env.size=[8,8]"],
     "the config's env: size .* is too small for a 3-cell room"),
    (["--strategy", "cpa", "--set", "env.size=[10,10]"],
     r"the config's env: size must be \(width, height\) in pixels, two integers >= 18"),
    # the networks' own checks, on the meta device before Ray (they ran in the learner)
    (["--strategy", "cpa", "--config", "test", "--set", "env.size=[32,32]"],
     r"the config's model: image shape \(32, 32, 3\) is too small for encoder kernels"),
    (["--strategy", "cpa", "--config", "test", "--set", "model.decoder_kernels=[5,6,6]"],
     r"the config's model: decoder kernels \[5, 6, 6\] give 32x32 images, not 64x64"),
    # sizes torch cannot hold, even on the meta device (a C++ traceback, exit 1)
    (["--strategy", "cpa", "--config", "test", "--set", "model.deter=2000000000"],
     "the config's model: Storage size calculation overflowed"),
    (["--strategy", "cpa", "--set", "model.deter=1e30"],
     "'model.deter' must be at most 2,147,483,647"),
    # sizes torch can hold on the meta device but this machine cannot (an out-of-memory kill
    # in the learner): 31 billion parameters, 460 GiB of weights, gradients and Adam moments
    (["--strategy", "cpa", "--config", "paper", "--set", "model.deter=100000"],
     r"the config's model has 30,886,909,069 parameters: their weights, gradients and Adam "
     r"moments alone take 460.3 GiB, more than this machine's [0-9.]+ GiB \(model.deter=100000"),
]
if not torch.cuda.is_available():  # the embedded Ray of a GPU-less machine cannot host it
    CASES.append((["--strategy", "cpa", "--config", "test", "--set", "run.device=cuda"],
                  "run.device is cuda, but this machine has no CUDA GPU"))


@pytest.mark.parametrize("argv,match", CASES)
def test_bad_input_exits_2_without_a_run_dir(clean_env, capsys, argv, match):
    argv = [a.replace("PORT", str(free_port())) for a in argv]
    logdir = clean_env / "run"
    code = launch.main(argv + ["--logdir", str(logdir)])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and err.startswith("error: ")
    import re

    assert re.search(match, err), err
    assert not logdir.exists() and not (clean_env / "runs").exists()


@pytest.mark.parametrize("argv,match", [(["--steps", "abc"], "invalid int value: 'abc'"),
                                        (["--strategy", "cpa", "--bogus"], "unrecognized")])
def test_malformed_command_line_is_one_line_too(clean_env, capsys, argv, match):
    with pytest.raises(SystemExit) as exit_info:
        launch.main(argv)
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and match in err, err


def test_resume_of_a_non_run_dir(clean_env, capsys):
    (clean_env / "notarun").mkdir()
    assert launch.main(["--resume", str(clean_env / "notarun")]) == 2
    assert "is not a run directory" in capsys.readouterr().err
    assert launch.main(["--resume", str(clean_env / "missing")]) == 2
    assert "missing' does not exist" in capsys.readouterr().err
    assert not (clean_env / "missing").exists()


def test_a_custom_set_without_pafc_is_one_warning_line(clean_env, capsys):
    plan = launch.prepare(launch.parse_args(["--strategy", "NaFc", "--config", "test",
                                             "--logdir", str(clean_env / "run")]))
    assert plan["strategy"] == "NaFc"
    assert plan["warnings"] == ["warning: custom strategy NaFc does not replay PaFc: every "
                                "strategy of the paper includes PaFc (the assigned task, "
                                "completed later)"]
    assert capsys.readouterr().err == ""  # main prints it once every check has passed
    assert launch.main(["--strategy", "NaFc", "--config", "nope"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "unknown config 'nope'" in err, err  # no warning


def test_resume_of_a_finished_run_needs_a_larger_budget(clean_env, capsys):
    """Without --steps a finished run had nothing to do: Ray started, nothing ran, and
    run.json gained a resume entry. Refused before anything starts; --steps extends it."""
    run = _test_run(clean_env)  # a budget of 3000
    runlog.atomic_write_json(run / "state.json", {"env_steps": 3008})
    # stopped at its budget before the summary said finished (a signal at the very end):
    # resumed, which writes the final summary (how a sweep completes it)
    runlog.atomic_write_json(run / "summary.json", {"finished": False, "env_steps": 3008})
    assert launch.prepare(launch.parse_args(["--resume", str(run)]))["steps"] == 3000
    runlog.atomic_write_json(run / "summary.json", {"finished": True, "env_steps": 3008})
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    assert launch.main(["--resume", str(run)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "has taken 3008 env steps of its budget of 3000, so it is finished; give --steps " \
        "above 3008" in err, err
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before
    assert launch.prepare(launch.parse_args(["--resume", str(run), "--steps", "5000"]))[
        "steps"] == 5000


def test_resume_strategy_mismatch_and_existing_logdir(clean_env, capsys):
    from mtd.config import load_config

    run = clean_env / "run"
    runlog.write_run_info(run, runlog.make_run_info("cpa", 3, load_config("test"), "test",
                                                    30000))
    assert launch.main(["--resume", str(run), "--strategy", "ac"]) == 2
    assert "differs from the resumed run's 'cpa'" in capsys.readouterr().err
    for argv, match in ((["--config", "paper"], "--config 'paper' differs from the resumed "
                                                "run's 'test'"),
                        (["--seed", "7"], "--seed 7 differs from the resumed run's 3"),
                        (["--logdir", str(clean_env / "other")], "--logdir .* differs from "
                                                                 "--resume")):
        assert launch.main(["--resume", str(run), *argv]) == 2
        err = capsys.readouterr().err.strip()
        import re

        assert len(err.splitlines()) == 1 and re.search(match, err), err
    args = launch.parse_args(["--resume", str(run), "--config", "test", "--seed", "3",
                              "--strategy", "cpa", "--logdir", str(run)])
    assert launch.prepare(args)["seed"] == 3  # the same values are fine
    from mtd.config import CONFIG_DIR

    args = launch.parse_args(["--resume", str(run), "--config", str(CONFIG_DIR / "test.yaml"),
                              "--strategy", "CPA"])
    assert launch.prepare(args)["strategy"] == "cpa"  # other spellings of the same values
    assert not (clean_env / "other").exists()
    assert launch.main(["--strategy", "cpa", "--logdir", str(run)]) == 2
    assert "already holds a run" in capsys.readouterr().err


@pytest.mark.parametrize("override,match", [
    ("run.num_shards=2", "run.num_shards=2 differs from the resumed run's 1: its episodes "
                         "are stored per shard (shard_0); resume with run.num_shards=1"),
    ("replay.capacity=1000", "replay.capacity=1000 is below the resumed run's 50000"),
])
def test_resume_refuses_overrides_that_drop_stored_episodes(clean_env, capsys, override,
                                                            match):
    from mtd.config import load_config

    run = clean_env / "run"
    runlog.write_run_info(run, runlog.make_run_info("cpa", 0, load_config("test"), "test",
                                                    3000))
    before = sorted(p.name for p in run.iterdir())
    assert launch.main(["--resume", str(run), "--set", override]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err, err
    assert sorted(p.name for p in run.iterdir()) == before


def test_resume_accepts_a_larger_capacity(clean_env):
    from mtd.config import load_config

    run = clean_env / "run"
    runlog.write_run_info(run, runlog.make_run_info("cpa", 0, load_config("test"), "test",
                                                    3000))
    args = launch.parse_args(["--resume", str(run), "--set", "replay.capacity=60000"])
    assert launch.prepare(args)["cfg"].replay.capacity == 60000


def test_env_address_is_checked_too(clean_env, capsys, monkeypatch):
    monkeypatch.setenv("RAY_ADDRESS", f"127.0.0.1:{free_port()}")
    assert launch.main(["--strategy", "nr", "--logdir", str(clean_env / "r")]) == 2
    assert "no Ray cluster" in capsys.readouterr().err


def test_exit_status_from_the_command_line(clean_env):
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    out = subprocess.run([sys.executable, "-m", "mtd.launch", "--strategy", "nope",
                          "--logdir", str(clean_env / "r")], capture_output=True, text=True,
                         env=env, timeout=120)
    assert out.returncode == 2 and out.stderr.startswith("error: ")
    assert not (clean_env / "r").exists()


def _test_run(clean_env):
    from mtd.config import load_config

    run = clean_env / "run"
    runlog.write_run_info(run, runlog.make_run_info("cpa", 0, load_config("test"), "test",
                                                    3000))
    return run


@pytest.mark.parametrize("damage,match", [
    ("run.json", "run.json: not valid JSON"),
    ("state.json", "state.json: not valid JSON"),
    ("checkpoints/learner.json", "learner.json: not valid JSON"),
])
def test_resume_of_a_damaged_run_dir_is_one_line(clean_env, capsys, damage, match):
    run = _test_run(clean_env)
    (run / damage).parent.mkdir(exist_ok=True)
    (run / damage).write_text('{"env_steps": 12')  # torn by hand (our writes are atomic)
    assert launch.main(["--resume", str(run)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err, err


@pytest.mark.parametrize("key,value,match", [
    ("seed", "x", "run.json's seed is 'x', not an integer"),
    ("seed", 1.5, "run.json's seed is 1.5, not an integer"),
    ("steps", "many", "run.json's steps is 'many', not an integer"),
    ("config", [1, 2], "run.json's config is [1, 2], not a mapping"),
    ("strategy", 5, "run.json's strategy is 5, not a string"),
    ("config_name", 3, "run.json's config_name is 3, not a string"),
    ("seed", -4, "run.json's seed -4 or steps 3000 is out of range"),
])
def test_resume_of_a_run_json_with_wrong_kinds_of_values_is_one_line(clean_env, capsys, key,
                                                                      value, match):
    """Valid JSON with the wrong kinds of values raised deep in the resume (tracebacks)."""
    import json

    run = _test_run(clean_env)
    info = json.loads((run / "run.json").read_text())
    (run / "run.json").write_text(json.dumps({**info, key: value}))
    assert launch.main(["--resume", str(run)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err, err


@pytest.mark.parametrize("name,text,match", [
    ("state.json", '{"env_steps": -50, "updates": 0}', "state.json's env_steps is -50, not a"),
    ("state.json", '{"env_steps": 50, "updates": [1]}', "state.json's updates is [1], not a"),
    ("state.json", '{"env_steps": 50, "updates": true}', "state.json's updates is True, not"),
    ("state.json", '[50]', "state.json: must hold a JSON object"),
    ("checkpoints/learner.json", '{"updates": "12x"}', "learner.json's updates is '12x', not"),
    ("checkpoints/learner.json", '{"updates": 1.5}', "learner.json's updates is 1.5, not a"),
])
def test_resume_refuses_counters_that_are_not_counts(clean_env, capsys, name, text, match):
    """The driver reads state.json's and learner.json's counters once Ray is up: a damaged
    one was a traceback (exit 1) there; now one line, exit 2, before anything starts."""
    import ray

    run = _test_run(clean_env)
    (run / name).parent.mkdir(exist_ok=True)
    (run / name).write_text(text)
    assert launch.main(["--resume", str(run)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err, err
    assert (run / name).read_text() == text and not ray.is_initialized()


def test_address_local_is_the_embedded_ray(clean_env, monkeypatch):
    """``local`` (Ray's name for a new local instance; mtd.sweep passes it) is the embedded
    Ray, sized for the config and checked for CUDA; it was taken for a cluster address."""
    args = ["--strategy", "cpa", "--config", "test", "--logdir", str(clean_env / "r")]
    assert launch.prepare(launch.parse_args(args + ["--address", "local"]))["address"] is None
    monkeypatch.setenv("RAY_ADDRESS", "local")
    assert launch.prepare(launch.parse_args(args))["address"] is None
    assert launch.prepare(launch.parse_args(args + ["--address", "auto"]))["address"] == "auto"


def test_a_new_run_into_a_folder_holding_other_files_is_refused(clean_env, capsys):
    """Without run.json the folder is not a run, but a learner would load a checkpoint left
    there and the shards adopt (or evict) stray episode files: refused, as the sweep does; a
    folder holding only a launch lock (a launch refused after taking it) is fine."""
    logdir = clean_env / "r"
    (logdir / "replay" / "shard_0").mkdir(parents=True)
    (logdir / "replay" / "shard_0" / "000000000000.mtde").write_bytes(b"x")
    (logdir / "notes.txt").write_text("mine")
    argv = ["--strategy", "cpa", "--config", "test", "--logdir", str(logdir)]
    assert launch.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "exists but is not a run directory (no run.json; " \
        "it holds notes.txt, replay); move it away" in err, err
    assert (logdir / "notes.txt").read_text() == "mine"
    assert (logdir / "replay" / "shard_0" / "000000000000.mtde").read_bytes() == b"x"
    empty = clean_env / "e"
    empty.mkdir()
    (empty / launch.LOCK).write_text("")
    argv[-1] = str(empty)
    assert launch.prepare(launch.parse_args(argv))["run_dir"] == empty.resolve()


def test_a_resume_whose_env_overrides_change_the_tasks_is_refused(clean_env, capsys):
    """Without a checkpoint nothing else caught it: the driver rewrote run.json with the new
    env and deleted summary.json, then every episode was refused by replay (K=3 against the
    stored K=4), and every later resume kept the damage. Other env keys pass."""
    import ray

    from mtd.config import load_config

    run = clean_env / "run"
    runlog.write_run_info(run, runlog.make_run_info("cpa", 0, load_config("tiny"), "tiny",
                                                    3000))
    runlog.atomic_write_json(run / "summary.json", {"finished": False, "env_steps": 200})
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    assert launch.main(["--resume", str(run), "--set", "env.tiny_tasks=3"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--resume: the env overrides change num_tasks 3 " \
        "(stored 4); task_names" in err, err
    assert launch.main(["--resume", str(run), "--set", "env.size=[16,16]", "--set",
                        "model.encoder_kernels=[4,4]", "--set",
                        "model.decoder_kernels=[5,8]"]) == 2  # networks that fit 16 x 16
    assert "image_shape (16, 16, 3) (stored (32, 32, 3))" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before
    assert not ray.is_initialized()
    plan = launch.prepare(launch.parse_args(["--resume", str(run), "--set", "env.length=12"]))
    from mtd.loop import env_spec

    launch._check_resumed_env(plan, env_spec(plan["cfg"]))  # the same tasks and images: fine


@pytest.mark.parametrize("where", ["file", "under-file"])
def test_a_logdir_that_is_or_is_under_a_file_is_one_line(clean_env, capsys, where):
    blocker = clean_env / "afile"
    blocker.write_text("x")
    logdir = blocker if where == "file" else blocker / "run"
    assert launch.main(["--strategy", "cpa", "--config", "tiny", "--logdir", str(logdir)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{str(blocker)!r} is a file" in err, err
    assert blocker.read_text() == "x"


def test_resume_checks_the_checkpoint_before_anything_starts(clean_env, capsys):
    """A corrupt checkpoint, or a --set that changes the networks, is refused with one line
    before Ray starts (the learner would fail to construct, after every actor started)."""
    import ray

    from mtd.config import load_config
    from mtd.loop import env_spec
    from mtd.model import Agent

    run = _test_run(clean_env)
    cfg = load_config("test")
    spec = env_spec(cfg)
    agent = Agent(cfg, spec["num_tasks"], spec["num_actions"], spec["image_shape"])
    agent.save(run / "checkpoints" / "latest.ckpt")
    args = launch.parse_args(["--resume", str(run)])
    agent.updates = 37
    agent.save(run / "checkpoints" / "latest.ckpt")
    runlog.atomic_write_json(run / "checkpoints" / "learner.json", {"updates": 30})
    # intact and fitting: fine, and its count is what the learner restores (learner.json,
    # written after it, lags it when a kill fell between the two writes)
    assert launch._check_checkpoint(launch.prepare(args), spec) == 37
    assert launch.main(["--resume", str(run), "--set", "model.deter=32"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "does not match this agent: model.deter" in err, err
    data = bytearray((run / "checkpoints" / "latest.ckpt").read_bytes())
    data[100] ^= 0xFF
    (run / "checkpoints" / "latest.ckpt").write_bytes(bytes(data))
    assert launch.main(["--resume", str(run)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "is corrupt or truncated" in err, err
    (run / "checkpoints" / "latest.ckpt").unlink()  # a directory there read as "no
    (run / "checkpoints" / "latest.ckpt").mkdir()   # checkpoint yet": a fresh learner
    assert launch.main(["--resume", str(run)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "is a directory, not a checkpoint file" in err, err
    assert not ray.is_initialized()


def test_a_run_dir_in_use_by_another_launch_is_refused(clean_env, capsys):
    """Two launches never write one run directory (two sweeps on one logdir, a --resume while
    the run still goes): the second finds launch.lock held and stops with one line."""
    import ray

    run = _test_run(clean_env)
    plan = launch.prepare(launch.parse_args(["--resume", str(run)]))
    held = launch._lock_run_dir(plan)
    try:
        assert "pid " in (run / launch.LOCK).read_text()
        other = subprocess.run(
            [sys.executable, "-c", "import fcntl, sys; f = open(sys.argv[1], 'a+'); "
             "fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)", str(run / launch.LOCK)],
            capture_output=True, text=True, timeout=60)
        assert other.returncode != 0 and "BlockingIOError" in other.stderr  # held, truly
        with pytest.raises(launch.UsageError, match="is in use by another mtd.launch \\(pid "):
            launch._lock_run_dir(plan)
        assert launch.main(["--resume", str(run)]) == 2  # refused before Ray starts
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "is in use by another mtd.launch" in err, err
        assert not ray.is_initialized()
    finally:
        held.close()
    launch._lock_run_dir(plan).close()  # free again once the holder is gone
    new = launch.prepare(launch.parse_args(["--strategy", "cpa", "--config", "test",
                                            "--logdir", str(clean_env / "new")]))
    f = launch._lock_run_dir(new)
    f.close()
    runlog.write_run_info(clean_env / "new", runlog.make_run_info("cpa", 0, None, "test", 9))
    with pytest.raises(launch.UsageError, match="already holds a run"):  # made meanwhile
        launch._lock_run_dir(new)


def test_a_launch_refused_once_it_holds_the_lock_leaves_no_directory(clean_env, capsys,
                                                                     monkeypatch):
    """The lock is taken before Ray starts; an error there (no cluster, no GPU) removes the
    directories the launch made for the run, parents included, and keeps what existed."""
    def refuse(address, cfg):
        assert len(list(clean_env.rglob(launch.LOCK))) == 1  # held while Ray would start
        raise launch.UsageError("could not connect")

    monkeypatch.setattr(launch, "_connect", refuse)
    assert launch.main(["--strategy", "cpa", "--config", "test"]) == 2
    assert "could not connect" in capsys.readouterr().err
    assert not (clean_env / "runs").exists()
    kept = clean_env / "kept"
    (kept / "old").mkdir(parents=True)
    assert launch.main(["--strategy", "cpa", "--config", "test",
                        "--logdir", str(kept / "a" / "b")]) == 2
    assert sorted(p.name for p in kept.iterdir()) == ["old"]


def test_a_run_that_fails_once_started_prints_one_line_and_exits_1(clean_env, capsys,
                                                                   monkeypatch):
    """The driver's RunError (an actor's error, tested in test_runtime.py) becomes one
    ``error:`` line and exit status 1, apart from bad input's 2; the lock is let go."""
    from mtd.runtime import driver

    def fail(*args, **kwargs):
        raise driver.RunError("env actor 0 failed: OSError: disk full (continue with --resume)")

    monkeypatch.setattr(launch, "_connect", lambda address, cfg: True)
    monkeypatch.setattr(driver, "run_training", fail)
    run = clean_env / "run"
    assert launch.main(["--strategy", "cpa", "--config", "test", "--logdir", str(run)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.splitlines() == ["error: env actor 0 failed: OSError: disk full (continue with "
                                "--resume)"], err
    launch._lock_run_dir({"run_dir": run, "resume": True}).close()  # the failed launch let go


@pytest.mark.parametrize("resources,device,refused", [
    ({"CPU": 8.0}, "auto", True), ({"CPU": 8.0, "GPU": 1.0}, "auto", False),
    ({"CPU": 8.0}, "cuda", False),  # an autoscaling cluster starts its GPU nodes on demand
])
def test_fp16_on_a_cluster_without_gpus_is_refused_after_connecting(monkeypatch, resources,
                                                                    device, refused):
    """run.device auto puts the learner on a CPU when the cluster has no GPU: with fp16 it
    failed in its constructor once every actor had started (exit 1); now one line, exit 2,
    and the connection is closed again."""
    import ray

    from mtd.config import load_config

    calls = []
    monkeypatch.setattr(ray, "init", lambda **kw: calls.append(("init", kw)))
    monkeypatch.setattr(ray, "cluster_resources", lambda: resources)
    monkeypatch.setattr(ray, "shutdown", lambda: calls.append(("shutdown", {})))
    cfg = load_config("test", ["run.precision=fp16", f"run.device={device}"])
    if refused:
        with pytest.raises(launch.UsageError, match="run.precision is fp16, but the Ray "
                           "cluster at '10.0.0.1:6379' has no GPU now"):
            launch._connect("10.0.0.1:6379", cfg)
        assert [c[0] for c in calls] == ["init", "shutdown"]
    else:
        assert launch._connect("10.0.0.1:6379", cfg) is False
        assert [c[0] for c in calls] == ["init"]


def _tree(path):
    """Every file under ``path`` with its bytes and mtime, and the directories' mtimes."""
    return sorted((str(p.relative_to(path)), p.stat().st_mtime_ns,
                   p.read_bytes() if p.is_file() else None) for p in [path, *path.rglob("*")])


def test_a_resume_whose_run_json_strategy_is_damaged_is_refused_and_touches_nothing(
        clean_env, capsys):
    """A run.json strategy of 'bogus' passed every check: the driver rewrote run.json and
    removed summary.json, then the shards failed after Ray had started."""
    import json

    run = _test_run(clean_env)
    info = json.loads((run / "run.json").read_text())
    (run / "run.json").write_text(json.dumps({**info, "strategy": "bogus"}))
    (run / "summary.json").write_text("{}")
    before = _tree(run)
    assert launch.main(["--resume", str(run)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "run.json's strategy 'bogus' is not one" in err, err
    import ray

    assert _tree(run) == before and not ray.is_initialized()


def test_a_resume_refused_after_the_lock_leaves_the_run_directory_as_it_was(clean_env, capsys,
                                                                           monkeypatch):
    """A resume refused once it held the lock left a launch.lock the run did not have."""
    run = _test_run(clean_env)
    before = _tree(run)

    def refuse(address, cfg):
        assert (run / launch.LOCK).is_file()
        raise launch.UsageError("could not connect")

    monkeypatch.setattr(launch, "_connect", refuse)
    assert launch.main(["--resume", str(run)]) == 2
    assert "could not connect" in capsys.readouterr().err
    assert [entry[0] for entry in _tree(run)] == [entry[0] for entry in before]
    (run / launch.LOCK).write_text("pid 1 on earlier\n")  # a lock the run had is kept
    assert launch.main(["--resume", str(run)]) == 2
    assert (run / launch.LOCK).is_file()


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_a_resume_asking_for_cuda_here_is_refused_before_the_lock(clean_env, capsys):
    run = _test_run(clean_env)
    before = _tree(run)
    assert launch.main(["--resume", str(run), "--set", "run.device=cuda"]) == 2
    assert "run.device is cuda, but this machine has no CUDA GPU" in capsys.readouterr().err
    assert _tree(run) == before


def test_a_resume_names_run_json_for_its_stored_config_and_budget(clean_env, capsys):
    """Errors in what the run stored read as the user's own: 'unknown config key' with no
    --set given, '--steps 3000 must be at least ...' with no --steps given."""
    import json

    run = _test_run(clean_env)
    info = json.loads((run / "run.json").read_text())
    bad = {**info, "config": {**info["config"], "model": {**info["config"]["model"], "foo": 1}}}
    (run / "run.json").write_text(json.dumps(bad))
    assert launch.main(["--resume", str(run)]) == 2
    err = capsys.readouterr().err.strip()
    assert "run.json's config: unknown config key 'model.foo'" in err, err
    (run / "run.json").write_text(json.dumps(info))
    assert launch.main(["--resume", str(run), "--set", "replay.prefill=5000"]) == 2
    err = capsys.readouterr().err.strip()
    assert "the resumed run's budget (run.json's steps) 3000 must be at least 5010" in err, err
    assert "--steps" not in err


@pytest.mark.parametrize("module,argv,message", [
    ("mtd.launch", ["--bogus"], "unrecognized arguments: --bogus"),
    ("mtd.sweep", ["--seeds", "x"], "argument --seeds: invalid int value: 'x'"),
    ("mtd.report", ["run", "--curves", "bad"], "argument --curves: invalid choice: 'bad'"),
    ("mtd.demo", ["--episodes", "0"], "--episodes must be at least 1, got 0"),
    ("mtd.bench.env", ["--bogus"], "unrecognized arguments: --bogus"),
    ("mtd.bench.learner", ["--repeats", "x"], "argument --repeats: invalid int value: 'x'"),
])
def test_every_command_refuses_a_malformed_command_line_in_one_line(capsys, module, argv,
                                                                     message):
    """Only mtd.launch did: the others printed argparse's usage block first."""
    import importlib

    with pytest.raises(SystemExit) as exit_info:
        importlib.import_module(module).main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"error: {message}"), err
    assert "--help lists the arguments" in err and "usage:" not in err


def test_a_relative_logdir_under_ray_jobs_is_warned_about(clean_env, monkeypatch):
    """Under Ray Jobs the working directory is Ray's copy of the project, deleted later: a
    relative --logdir put the run there without a word (only a missing one was handled)."""
    monkeypatch.chdir(clean_env)
    monkeypatch.setenv("RAY_JOB_CONFIG_JSON_ENV_VAR", "{}")
    plan = launch.prepare(launch.parse_args(["--strategy", "cpa", "--config", "tiny",
                                             "--logdir", "runs/x"]))
    assert any("--logdir 'runs/x' is relative: under Ray Jobs" in w for w in plan["warnings"])
    plan = launch.prepare(launch.parse_args(["--strategy", "cpa", "--config", "tiny",
                                             "--logdir", str(clean_env / "abs")]))
    assert not plan["warnings"]
    monkeypatch.delenv("RAY_JOB_CONFIG_JSON_ENV_VAR")
    plan = launch.prepare(launch.parse_args(["--strategy", "cpa", "--config", "tiny",
                                             "--logdir", "runs/y"]))
    assert not plan["warnings"]  # a plain launch: relative to where it was started
