"""The driver's stop and failure paths (design section 8: "on Ctrl-C or SIGTERM stops cleanly
with a final checkpoint"; docs/runtime.md: a run that fails writes summary.json naming the
error), exercised on the real ``run_training`` with its Ray calls replaced by an in-process
fake, in a child process (a signal the driver does not take ends the child, not pytest).

No cluster: these check which files the driver writes and what it tells its actors, the
parts a Ray test cannot time (a signal during startup or teardown).
"""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

HARNESS = textwrap.dedent('''
    import json, os, signal, sys, time, types
    from pathlib import Path

    import mtd  # first: numba's target (mtd.numba_target)
    import ray
    import mtd.runtime.driver as drv
    from mtd import runlog
    from mtd.config import load_config
    from mtd.tasks import TASKS

    mode, run_dir = sys.argv[1], Path(sys.argv[2])
    cfg = load_config("test")
    runlog.write_run_info(run_dir, runlog.make_run_info("cpa", 0, cfg, "test", 1000, TASKS))
    runlog.atomic_write_json(run_dir / "state.json", {"env_steps": 100, "updates": 3})
    (run_dir / ".state.json.k2x_9qzr.tmp").write_text("a write killed before its rename")
    events, logs = [], []

    class Ref:
        def __init__(self, value, ready=lambda: True):
            self.value, self.ready = value, ready

    def get(x, timeout=None):
        if isinstance(x, list):
            return [get(i) for i in x]
        return x.value() if callable(x.value) else x.value

    def wait(refs, num_returns=1, timeout=None):
        done = [r for r in refs if r.ready()]
        if mode in ("teardown", "clean") and not events:
            events.append("sigterm 1")  # once the loop runs: handled, the clean stop
            os.kill(os.getpid(), signal.SIGTERM)
        return done, [r for r in refs if r not in done]

    def kill(actor, no_restart=True):
        events.append("kill " + actor.name)
        if mode == "teardown" and actor.name == "learner":
            os.kill(os.getpid(), signal.SIGTERM)  # a supervisor repeating it
            time.sleep(0.2)

    drv.ray = types.SimpleNamespace(get=get, wait=wait, kill=kill, exceptions=ray.exceptions)
    stopped = {"v": False}

    def method(f):
        return types.SimpleNamespace(remote=lambda *a, **k: Ref(lambda: f(*a, **k)))

    def actor(name, **methods):
        return types.SimpleNamespace(name=name, **methods)

    def status():
        return {"env_steps": 100, "updates": 3, "budget": 1000, "final_updates": 50,
                "ready": True, "done": False, "ratio": 0.1, "target_ratio": 0.1, "version": 3,
                "episodes": 0, "stopped": stopped["v"], "learner_wait_s": 0, "learner": {},
                "uptime_s": 1, "weights_long_polls": 0}

    def stop():
        events.append("coordinator stop")
        stopped["v"] = True

    def failing_eval():
        raise RuntimeError("eval bug")

    coordinator = actor("coordinator", status=method(status), stop=method(stop),
                        drain_episodes=method(lambda: []))
    shard = actor("shard", size=method(lambda: {"steps": 1, "episodes": 1}),
                  stats=method(lambda: {"num_steps": 1, "num_episodes": 1, "per_variation": {}}))
    info = {"updates": 3, "wait_fraction": 0, "updates_per_s": 1, "restored": True,
            "torch_threads": 1, "node_id": "n"}
    learner = actor("learner", run=types.SimpleNamespace(
        remote=lambda: Ref(info, ready=lambda: stopped["v"])))
    env = actor("env", run=types.SimpleNamespace(
        remote=lambda: Ref({"node_id": "n", "version": 3}, ready=lambda: stopped["v"])))
    evaluator = None
    if mode == "eval":
        evaluator = actor("eval", run=types.SimpleNamespace(remote=lambda: Ref(failing_eval)))
    envs = [env]
    if mode == "pending":  # a second env actor that a cluster without the CPUs never placed
        def never():
            raise AssertionError("ray.get on an actor task that never ends")

        envs[0] = actor("env", run=types.SimpleNamespace(  # took every step and returned
            remote=lambda: Ref({"node_id": "n", "version": 3})))
        envs.append(actor("env-pending", run=types.SimpleNamespace(
            remote=lambda: Ref(never, ready=lambda: False))))
    run = drv.Run(coordinator, [shard], learner, envs, evaluator)

    def start_actors(*args, **kwargs):
        if mode == "startup":
            os.kill(os.getpid(), signal.SIGTERM)  # while the actors start
            time.sleep(0.2)
        return run

    drv.start_actors = start_actors
    if mode == "oserror":  # the disk fills: the third state.json write of the loop fails
        real = drv.runlog.atomic_write_json
        writes = []

        def atomic_write_json(path, obj):
            if Path(path).name == "state.json":
                writes.append(path)
                if len(writes) == 3:
                    raise OSError(28, "No space left on device")
            return real(path, obj)

        drv.runlog.atomic_write_json = atomic_write_json
    if mode in ("eval", "pending"):  # the learner ends the run after a few polls
        polls = []
        learner.run = types.SimpleNamespace(remote=lambda: Ref(
            info, ready=lambda: polls.append(1) or len(polls) > 5))
    out = {}
    try:
        drv.run_training(cfg, "test", "cpa", 1000, 0, run_dir, {"task_names": list(TASKS)},
                         resume=True, progress=False, poll_s=0.01, checkpoint_updates=3,
                         log=lambda *a: logs.append(str(a[0]).strip()))
    except drv.RunError as exc:
        out["error"] = str(exc)
    out["events"], out["logs"] = events, logs
    print(json.dumps(out))
''')


def _drive(tmp_path: Path, mode: str) -> tuple[dict, dict | None]:
    script = tmp_path / "harness.py"
    script.write_text(HARNESS)
    run_dir = tmp_path / "run"
    proc = subprocess.run([sys.executable, str(script), mode, str(run_dir)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-3000:])
    summary = run_dir / "summary.json"
    return (json.loads(proc.stdout.strip().splitlines()[-1]),
            json.loads(summary.read_text()) if summary.exists() else None)


@pytest.mark.parametrize("mode", ["startup", "teardown", "clean"])
def test_a_sigterm_at_any_point_stops_the_run_with_a_summary(tmp_path, mode):
    """One SIGTERM while a resume's actors start (it had removed the old summary.json), or
    a second one while the run winds down, ended the process (exit 143) with no summary."""
    out, summary = _drive(tmp_path, mode)
    assert summary is not None and summary["stopped_by_signal"] is True
    # what a kill between an atomic write and its rename left is removed when the run starts
    assert not (tmp_path / "run" / ".state.json.k2x_9qzr.tmp").exists()
    assert summary["finished"] is False and summary["error"] is None
    assert "error" not in out
    # the learner was told to stop (its final checkpoint) before anything was killed
    assert out["events"].index("coordinator stop") < out["events"].index("kill learner")


def test_a_driver_error_stops_the_run_cleanly_and_names_itself(tmp_path):
    """An OSError in the driver's loop (a full disk under state.json) went straight to
    killing every actor: no final checkpoint, no summary, a traceback from mtd.launch."""
    out, summary = _drive(tmp_path, "oserror")
    assert "the driver failed: OSError: [Errno 28] No space left on device" in out["error"]
    assert out["events"].index("coordinator stop") < out["events"].index("kill learner")
    assert summary is not None and summary["finished"] is False
    assert summary["error"].startswith("the driver failed: OSError")


def test_an_evaluator_error_is_named_in_the_summary(tmp_path):
    """Its task's ref was dropped, so an error ended greedy evaluation without a word."""
    out, summary = _drive(tmp_path, "eval")
    assert "error" not in out
    assert summary["eval_error"] == "RuntimeError: eval bug", summary.get("eval_error")


def test_an_env_actor_never_placed_does_not_hold_the_run_for_ever(tmp_path):
    """On a cluster with fewer CPUs than the run asks for, one env actor was never placed;
    the others took every step and the learner ended, and the driver's ray.get on the
    pending actor's task waited for ever: no summary.json, no exit."""
    out, summary = _drive(tmp_path, "pending")
    assert "error" not in out
    assert summary is not None and summary["error"] is None
    assert any("env actor(s) [1] had not returned" in line for line in out["logs"]), out["logs"]
    assert "kill env-pending" in out["events"]


def test_a_replay_bigger_than_the_clusters_memory_is_named_before_the_actors_start():
    """The paper preset's 2M replay steps are 23 GiB in the shards' memory: on this 24 GiB
    machine (Ray's memory resource 17.5 GiB) such a run failed hours in, when replay filled,
    with no word at its start."""
    from mtd.config import load_config
    from mtd.runtime.driver import memory_shortfall

    spec = {"num_tasks": 22, "image_shape": (64, 64, 3)}
    paper = load_config("paper")
    warning = memory_shortfall(paper, spec, {"CPU": 2.0, "memory": 17.5 * 2**30})
    assert warning.startswith("warning: replay.capacity=2,000,000 steps of 12,411 bytes is "
                              "23.1 GiB in the replay shards' memory once full, and the "
                              "cluster has 17.5 GiB"), warning
    assert memory_shortfall(paper, spec, {"CPU": 2.0, "memory": 24 * 2**30}) is None
    laptop = load_config("laptop")  # 200k steps, 2.3 GiB: a laptop's 8 GiB hold it
    assert memory_shortfall(laptop, spec, {"memory": 8 * 2**30}) is None
    assert memory_shortfall(paper, spec, {"CPU": 2.0}) is None  # the cluster does not say


def test_a_cluster_short_of_cpus_is_named_before_the_actors_start():
    from mtd.config import load_config
    from mtd.runtime.driver import cpu_shortfall

    run = load_config("paper").run  # 2 env actors and a 1-CPU learner
    assert run.num_env_actors == 2 and run.learner_cpus == 1
    warning = cpu_shortfall(run, {"CPU": 2.0})
    assert warning.startswith("warning: the cluster has 2 CPUs, this run's actors ask for 3")
    assert cpu_shortfall(run, {"CPU": 3.0}) is None
    assert cpu_shortfall(load_config("laptop").run, {"CPU": 2.0}) is None  # a 2-core laptop
