"""The GPU check script (cluster/gpu-check.sh) and the training benchmark it runs, on CPU.

The script is meant for a lent machine with a GPU; here it runs every step but the compiled
one on CPU with the test and tiny presets, so that a change that breaks a step shows up
before a GPU session spends its minutes on it.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_gpu_check_script_runs_every_step_on_cpu(tmp_path):
    env = dict(os.environ, OUT=str(tmp_path), PYTHON=sys.executable, MTD_CHECK_DEVICE="cpu",
               MTD_CHECK_CONFIG="test", MTD_CHECK_TRAIN_CONFIG="tiny", MTD_CHECK_REPEATS="2",
               MTD_CHECK_UPDATES="12", MTD_CHECK_PREFILL="100", MTD_CHECK_COMPILE="0",
               MTD_CHECK_WHEELS=str(tmp_path / "no-wheels"), OMP_NUM_THREADS="1")
    proc = subprocess.run(["bash", str(ROOT / "cluster" / "gpu-check.sh")], env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = (tmp_path / "summary.txt").read_text().splitlines()
    assert [line.split(":")[0] for line in summary] == ["versions", "learner", "training",
                                                        "profile"]
    assert all(" exit 0 in " in line for line in summary), summary
    learner = (tmp_path / "learner.txt").read_text()
    assert learner.startswith("== learner (limit 150 s): ")  # the default 390 s budget
    assert "fp32 eager" in learner and "fast path" in learner and "speed-up" in learner
    assert "phases of one fast-path (" in (tmp_path / "profile.txt").read_text()
    figures = json.loads((tmp_path / "training.json").read_text())
    assert figures["device"] == "cpu" and figures["env"] == "tiny"
    assert figures["updates"] == 12 and figures["prefill_steps"] == 100
    # one update per train_every (2) env steps after the prefill; envs step in lockstep
    assert figures["env_steps"] >= 100 + 12 * 2
    assert figures["train_updates_per_s"] > 0 and figures["train_step_median_s"] > 0
    assert figures["episodes"] > 0 and figures["model_loss_first"] > 0
    # the env set-up is timed apart from the prefill (0 when it was inside), and the cold
    # first update apart from the median of the others
    assert figures["setup_seconds"] > 0 and figures["prefill_seconds"] > 0
    assert figures["train_step_first_s"] > 0


def test_gpu_check_script_fails_when_a_step_fails(tmp_path):
    env = dict(os.environ, OUT=str(tmp_path), PYTHON=sys.executable, MTD_CHECK_DEVICE="cpu",
               MTD_CHECK_CONFIG="no-such-preset", MTD_CHECK_TRAIN_CONFIG="no-such-preset",
               MTD_CHECK_COMPILE="0", MTD_CHECK_WHEELS=str(tmp_path / "no-wheels"))
    proc = subprocess.run(["bash", str(ROOT / "cluster" / "gpu-check.sh")], env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    summary = (tmp_path / "summary.txt").read_text()
    assert "versions: exit 0" in summary and "learner: exit 0" not in summary


def test_gpu_check_script_stops_a_step_at_its_time_limit(tmp_path):
    """MTD_CHECK_LIMIT (150 s by default): a step that hangs is killed at its limit, listed
    with timeout's status, and the steps after it still run. The benches are replaced by a
    hang (a PYTHON whose ``-m`` runs sleep); the versions step runs the real interpreter."""
    fake = tmp_path / "python"
    fake.write_text(f'#!/bin/sh\nif [ "$1" = -m ]; then exec sleep 60; fi\n'
                    f'exec {sys.executable} "$@"\n')
    fake.chmod(0o755)
    env = dict(os.environ, OUT=str(tmp_path / "out"), PYTHON=str(fake),
               MTD_CHECK_DEVICE="cpu", MTD_CHECK_COMPILE="0", MTD_CHECK_LIMIT="2",
               MTD_CHECK_MIN_STEP="1", MTD_CHECK_WHEELS=str(tmp_path / "no-wheels"))
    proc = subprocess.run(["bash", str(ROOT / "cluster" / "gpu-check.sh")], env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    summary = (tmp_path / "out" / "summary.txt").read_text().splitlines()
    assert [line.split(":")[0] for line in summary] == ["versions", "learner", "training",
                                                        "profile"]
    # (the real versions step may or may not import torch within 2 s: not asserted)
    assert all(" exit 124 in " in line for line in summary[1:]), summary  # killed at 2 s
    assert (tmp_path / "out" / "learner.txt").read_text().startswith("== learner (limit 2 s)")


def test_gpu_check_script_skips_the_steps_its_budget_cannot_hold(tmp_path):
    # the device call's timeout is 420 s and five steps of 150 s would not fit: steps share
    # one budget, and a step that would get less than MTD_CHECK_MIN_STEP seconds is skipped
    env = dict(os.environ, OUT=str(tmp_path), PYTHON=sys.executable, MTD_CHECK_DEVICE="cpu",
               MTD_CHECK_CONFIG="test", MTD_CHECK_BUDGET="0",
               MTD_CHECK_WHEELS=str(tmp_path / "no-wheels"))
    proc = subprocess.run(["bash", str(ROOT / "cluster" / "gpu-check.sh")], env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    summary = (tmp_path / "summary.txt").read_text().splitlines()
    assert [line.split(":")[0] for line in summary] == ["versions", "learner", "training",
                                                        "profile", "compile"]
    assert all(" skipped, " in line and "of the 0 s budget" in line for line in summary)
    assert not (tmp_path / "learner.txt").exists()


def test_training_benchmark_refuses_bad_arguments_and_says_why(capsys, one_thread):
    from mtd.bench import training

    with pytest.raises(SystemExit):
        training.main(["--config", "tiny", "--updates", "0"])
    assert "--updates must be at least 1, got 0" in capsys.readouterr().err
    # tiny episodes last 10 steps: after one prefill step and one update's 2 steps none has
    # finished, so no update can run, and the benchmark says so instead of dividing by zero
    assert training.main(["--config", "tiny", "--prefill", "1", "--updates", "1"]) == 1
    assert "no learner update ran" in capsys.readouterr().out
    # one update: its "median of the others" was the cold update itself
    assert training.main(["--config", "tiny", "--prefill", "40", "--updates", "1"]) == 0
    out = capsys.readouterr().out
    assert "one cold update of" in out and "median" not in out.split("train_step")[1], out


def test_training_benchmark_ends_the_prefill_where_the_policy_first_acts():
    """The prefill's figure is the random-policy env alone: it ends at the policy's first call
    (the loop acts from the first step after the prefill), not at the first update, which
    waits for a finished episode in replay and so could count acting steps as prefill."""
    import time
    from types import SimpleNamespace

    from mtd.bench import training

    calls = []
    agent = SimpleNamespace(policy=lambda obs, state: calls.append((obs, state)) or (7, state))
    marks: dict[str, float] = {}
    training._mark_acting(agent, marks)
    assert marks == {} and calls == []  # wrapping is not acting
    before = time.perf_counter()
    assert agent.policy("obs", None) == (7, None)
    after = time.perf_counter()
    assert list(marks) == ["acting"] and before <= marks["acting"] <= after
    first = marks["acting"]
    assert agent.policy("obs2", "s") == (7, "s")  # later calls pass through, mark unchanged
    assert marks == {"acting": first} and calls == [("obs", None), ("obs2", "s")]
