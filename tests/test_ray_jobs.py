"""Ray Jobs: `ray start --head` in a temporary directory, then `ray job submit -- python -m
mtd.launch`, as a user on a laptop would, and a `--working-dir .` job, as on a cluster. The
cluster is stopped with every process it started, pass or fail; the test asserts states and
files, never timings."""

import json
import os
import subprocess
import time
from pathlib import Path

import pytest

from mtd import runlog
from ray_helpers import VENV_BIN, ray_start_head

REPO = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.timeout(900)


def _submit(dashboard, env, job_id, args, entrypoint):
    cmd = [os.path.join(VENV_BIN, "ray"), "job", "submit", "--address", dashboard, *args,
           "--submission-id", job_id, "--no-wait", "--", *entrypoint]
    for attempt in range(30):  # the dashboard's job agent comes up after `ray start`
        out = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True,
                             timeout=300)
        if out.returncode == 0 or "No available agent" not in out.stdout + out.stderr:
            break
        time.sleep(2)
    assert out.returncode == 0, out.stdout + out.stderr


def _wait(client, job_id):
    from ray.job_submission import JobStatus

    deadline = time.time() + 600
    status = client.get_job_status(job_id)
    while status not in (JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.STOPPED):
        assert time.time() < deadline, "job did not finish"
        time.sleep(2)
        status = client.get_job_status(job_id)
    logs = client.get_job_logs(job_id)
    assert status == JobStatus.SUCCEEDED, logs
    return logs


def test_ray_job_submit(tmp_path):
    """`ray start --head`, then the laptop's `ray job submit -- python -m mtd.launch` (the
    checkout installed in the venv that started Ray: its code and its compiled kernels), and a
    `--working-dir .` job, as on a cluster whose nodes lack the checkout: it runs from Ray's
    copy of the project (uploaded without .venv and caches) and reads its configs there.
    (A whole run under --working-dir took 64 s here against 24 s, compiling the kernels
    again in the copy: docs/runtime.md.)"""
    from ray.job_submission import JobSubmissionClient

    run_dir = tmp_path / "jobrun"
    job_id = f"mtd-test-{os.getpid()}-{int(time.time())}"
    probe = ("import mtd, mtd.config as c; from pathlib import Path; "
             "print('MTD_FROM', Path(mtd.__file__).resolve().parent.parent); "
             "print('PAPER_BATCH', c.load_config('paper').replay.batch)")
    with ray_start_head(num_cpus=2) as (dashboard, env):
        _submit(dashboard, env, job_id, [],
                ["python", "-m", "mtd.launch", "--strategy", "ac", "--config", "test",
                 "--steps", "1500", "--logdir", str(run_dir), "--no-progress"])
        _submit(dashboard, env, job_id + "-wd", ["--working-dir", str(REPO)],
                ["python", "-c", probe])
        client = JobSubmissionClient(dashboard)
        logs = _wait(client, job_id)
        assert "Overall score" in logs
        copied = _wait(client, job_id + "-wd")
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["finished"] and summary["strategy"] == "ac"
    assert (run_dir / "checkpoints" / "latest.ckpt").is_file()
    assert runlog.read_stats(run_dir / "stats.jsonl")
    where = Path(copied.split("MTD_FROM ")[1].split()[0])
    assert where != REPO and "working_dir_files" in str(where), copied  # Ray's copy
    assert "PAPER_BATCH 16" in copied
