"""The driver: places the actors of a run, watches it, and writes what it produced.

:func:`run_training` is what ``python -m mtd.launch`` calls once its arguments are valid and
Ray is connected. It

* writes ``run.json`` (new runs) and starts the coordinator, S replay shards, the learner and
  the env actors (env actors and shards spread over the nodes, the learner on a GPU when the
  cluster has one), each restarted by Ray when it dies (``max_restarts=-1``) with its
  in-flight calls retried;
* polls the coordinator: appends the finished episodes to ``stats.jsonl``, writes
  TensorBoard scalars (per-task success, scores, fps, achieved ratio, replay sizes, what the
  strategy replays per variation, policy lag) under ``tb/``, keeps ``state.json`` (the run's
  counters) current, and draws the progress bar;
* stops cleanly when the budget is spent, or on Ctrl-C / SIGTERM (the learner writes a final
  checkpoint either way), then writes ``summary.json`` and prints the per-task table.
"""

from __future__ import annotations

import contextlib
import re
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import ray

from mtd import runlog
from mtd.atomic import make_dirs, remove_stale_temps
from mtd.config import Config, config_to_dict
from mtd.records import entry_nbytes
from mtd.runtime.actors import EnvActor, EvalActor, Learner, ShardActor, policy_lags
from mtd.runtime.coordinator import Coordinator

STATE = runlog.STATE
RESTART = {"max_restarts": -1, "max_task_retries": -1}
# how long the driver waits for the env actors' tasks once the learner has ended (they have
# no steps left to take, only their last sends): one that a cluster without the CPUs never
# placed never returns, and ray.get on it kept the driver, and the run, for ever. After a
# stop (a signal, a failure) the shorter wait, well inside the stop windows of ray job stop
# and the sweep (300 s), which must also hold the learner's final checkpoint
ENV_END_TIMEOUT_S = 120.0
ENV_END_STOPPED_TIMEOUT_S = 30.0


class RunError(RuntimeError):
    """A run that cannot go on (an actor's task failed with an error, not a death that Ray
    restarts): the message names the actor and the error. ``summary.json`` (``error`` set) is
    written first, and the learner's final checkpoint too unless the learner is what failed
    (then its last periodic one stays)."""


_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_RAISED = re.compile(r"^[A-Za-z_][\w.]*(Error|Exception|Exit|Interrupt)\b.*")
# the dead actor's process title: ray::[<namespace>:<run dir>:]<name>:<Class>.__init__()
_INIT_TITLE = re.compile(r"ray::(?:\S*?([\w.-]+):)?(\w+)\.__init__\(\)")


def _first_line(exc: BaseException) -> str:
    """The innermost error of a Ray task failure, one line.

    A task's error carries its cause. An actor whose constructor raised dies with an
    ``ActorDiedError`` whose message is the constructor's whole remote traceback (colour codes
    included): the line that names the error is its last, which the 400-character cut used
    to drop, and which actor died is in its process title (the failing task may be another
    actor's call to it: the learner sampling a dead shard)."""
    cause = getattr(exc, "cause", None) or exc
    text = _ANSI.sub("", f"{type(cause).__name__}: {cause}")
    if getattr(cause, "actor_init_failed", False) or getattr(exc, "actor_init_failed", False):
        raised = [m.group(0) for m in map(_RAISED.match, text.splitlines()[1:]) if m]
        if raised:
            title = _INIT_TITLE.search(text)
            who = ("an actor" if title is None else title.group(2) if title.group(1) is None
                   else f"{title.group(1)} ({title.group(2)})")
            text = (f"{type(cause).__name__}: {who} died in its constructor, which raised "
                    f"{raised[-1]}")
    return " ".join(text.split())[:400]


def read_state(run_dir: Path) -> dict:
    """The counters a stopped run left (``state.json``), or zeros for a new run."""
    state = runlog._read_json(Path(run_dir) / STATE) or {}
    return {"env_steps": int(state.get("env_steps", 0)), "updates": int(state.get("updates", 0))}


def _no_episode(run) -> bool:
    """Whether replay holds no episode in any shard (a shard that does not answer: False)."""
    try:
        return sum(s["episodes"] for s in ray.get([sh.size.remote() for sh in run.shards])) == 0
    except Exception:
        return False


def _learner_updates(run_dir: Path) -> int:
    state = runlog._read_json(Path(run_dir) / runlog.CHECKPOINT_DIR / "learner.json") or {}
    return int(state.get("updates", 0))


class _StopFlag:
    """Set by Ctrl-C or SIGTERM; once set, a second Ctrl-C exits at once, and more SIGTERMs
    change nothing: supervisors repeat SIGTERM (``ray job stop`` signals a sweep job's whole
    process tree and the sweep passes it on to its runs), and taking the repeat for "now"
    cost every run of a stopped sweep job its final checkpoint."""

    def __init__(self):
        self.event = threading.Event()
        self._old = {}

    def _handle(self, signum, frame):
        if self.event.is_set() and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.event.set()

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)


class Run:
    """The actors of one run (created by :func:`start_actors`)."""

    def __init__(self, coordinator, shards, learner, env_actors, evaluator=None):
        self.coordinator, self.shards = coordinator, shards
        self.learner, self.env_actors = learner, env_actors
        self.evaluator = evaluator

    def kill(self) -> None:
        extra = [self.evaluator] if self.evaluator is not None else []
        for actor in [*self.env_actors, *extra, self.learner, *self.shards, self.coordinator]:
            try:
                ray.kill(actor, no_restart=True)
            except Exception:  # already gone
                pass


def learner_options(run, resources: dict) -> dict:
    """The learner actor's Ray options for ``cfg.run`` on a cluster with ``resources`` now.

    ``run.device`` cuda asks for a GPU even when no GPU node is up yet, so that an
    autoscaler starts one for the request; auto takes a GPU when the cluster has one now,
    else the CPU. The ``learner`` custom resource is asked for when the cluster defines it."""
    gpu = run.device == "cuda" or (run.device == "auto" and resources.get("GPU", 0) >= 1)
    opts = {"num_cpus": run.learner_cpus, "num_gpus": 1 if gpu else 0, **RESTART}
    if "learner" in resources:  # a cluster that marks its learner node
        opts["resources"] = {"learner": 1}
    return opts


def placement_options(run) -> dict:
    """Ray options of the 0-CPU actors that do real work (the replay shards hold replay in
    memory, the evaluator steps envs): 0.01 of the custom resource ``run.shard_resource``
    names, so that they land only on nodes that define it. Without it (the default) Ray may
    place them on any node, a 0-CPU head included: right after ``ray up`` the head is the
    only node, and a sweep's shards all went there."""
    name = run.shard_resource
    return {"resources": {name: 0.01}} if name else {}


def actor_name(run_dir: Path, role: str) -> str:
    """The name of a run's actor (``coordinator``, ``learner``, ``shard-i``, ``env-i``)."""
    return f"mtd:{Path(run_dir).resolve()}:{role}"


def cpu_shortfall(run, resources: dict) -> str | None:
    """A warning when a cluster has fewer CPUs now than the run's actors ask for (the env
    actors one each, the learner ``run.learner_cpus``): those beyond wait to be placed, and
    without an autoscaler to add nodes they never are. None when it fits."""
    need = run.num_env_actors + learner_options(run, resources)["num_cpus"]
    have = resources.get("CPU", 0)
    if need <= have:
        return None
    return (f"warning: the cluster has {have:g} CPUs, this run's actors ask for {need:g} "
            f"({run.num_env_actors} env actors x 1, the learner {run.learner_cpus}): the "
            "ones beyond wait until an autoscaler adds nodes, or never; lower "
            "run.num_env_actors or add nodes")


def memory_shortfall(cfg: Config, spec: dict, resources: dict) -> str | None:
    """A warning when the replay shards, once full, would hold more than the cluster's memory
    (Ray's ``memory`` resource, what each node leaves beside its object store): the shards
    keep every stored step in memory, so such a run fails hours in, when replay fills (the
    paper preset's 2M steps are 23 GiB). None when it fits, or the cluster does not say."""
    have = resources.get("memory", 0)
    per_step = entry_nbytes(spec["num_tasks"], spec["image_shape"])
    need = cfg.replay.capacity * per_step
    if not have or need <= have:
        return None
    return (f"warning: replay.capacity={cfg.replay.capacity:,} steps of {per_step:,} bytes is "
            f"{need / 2**30:.1f} GiB in the replay shards' memory once full, and the cluster "
            f"has {have / 2**30:.1f} GiB (Ray's memory resource): the run runs out of memory "
            "before replay is full, unless an autoscaler adds nodes; lower replay.capacity or "
            "add nodes")


def placement_warnings(run, resources: dict) -> list[str]:
    """What the driver prints before it starts the actors on a cluster with ``resources``:
    :func:`cpu_shortfall`, and a ``run.shard_resource`` that no node defines now."""
    short = cpu_shortfall(run, resources)
    out = [short] if short else []
    if run.shard_resource and run.shard_resource not in resources:
        out.append(f"warning: no node defines the resource run.shard_resource names "
                   f"({run.shard_resource!r}) now: the replay shards and the evaluator wait "
                   "until an autoscaler adds one, or never")
    return out


def start_actors(cfg: Config, spec: dict, strategy: str, run_dir: Path, seed: int,
                 budget: int, inserts: int = 0, updates: int = 0, segment: int = 0,
                 log=print) -> Run:
    cfg_dict = config_to_dict(cfg)
    r = cfg.run
    resources = ray.cluster_resources()
    for warning in [*placement_warnings(r, resources), memory_shortfall(cfg, spec, resources)]:
        if warning:
            log(warning)
    name = lambda role: {"name": actor_name(run_dir, role)}  # noqa: E731
    coordinator = ray.remote(num_cpus=0)(Coordinator).options(**name("coordinator")).remote(
        r.train_every, cfg.replay.prefill, budget, r.ratio_tolerance, inserts, updates)
    per_shard = max(1, cfg.replay.capacity // r.num_shards)
    shard_cls = ray.remote(num_cpus=0, scheduling_strategy="SPREAD", **RESTART,
                           **placement_options(r))(ShardActor)
    shards = [shard_cls.options(**name(f"shard-{i}")).remote(
                  per_shard, str(run_dir / runlog.REPLAY_DIR / f"shard_{i}"), strategy,
                  seed, cfg.replay.prioritize_ends, index=i, segment=segment,
                  num_actions=spec["num_actions"], num_tasks=spec["num_tasks"],
                  image_shape=spec["image_shape"])
              for i in range(r.num_shards)]
    learner_opts = learner_options(r, resources)
    gpu = learner_opts["num_gpus"] > 0
    learner = ray.remote(**learner_opts)(Learner).options(**name("learner")).remote(
        cfg_dict, spec, str(run_dir), coordinator, shards, seed, "cuda" if gpu else "cpu",
        segment=segment)
    env_cls = ray.remote(num_cpus=1, scheduling_strategy="SPREAD", **RESTART)(EnvActor)
    env_actors = [env_cls.options(**name(f"env-{i}")).remote(
                      i, cfg_dict, spec, coordinator, shards, seed, segment=segment)
                  for i in range(r.num_env_actors)]
    evaluator = None
    if r.eval_every > 0:
        evaluator = ray.remote(num_cpus=0, **RESTART, **placement_options(r))(EvalActor).options(
            **name("eval")).remote(cfg_dict, spec, coordinator, seed, updates)
    return Run(coordinator, shards, learner, env_actors, evaluator)


class _Progress:
    def __init__(self, total: int, initial: int, enabled: bool):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True,
                            file=sys.stderr, mininterval=1.0)

    def update(self, status: dict, fps: float, scores: dict) -> None:
        if self.bar is None:
            return
        self.bar.n = min(status["env_steps"], self.bar.total)
        post = {"upd": status["updates"], "fps": f"{fps:.0f}", "ratio": f"{status['ratio']:.3f}"}
        if scores:
            post["overall"] = f"{scores['score/overall_rolling']:.2f}"
            post["assigned"] = f"{scores['score/assigned_rolling']:.2f}"
        self.bar.set_postfix(post, refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_training(cfg: Config, config_name: str, strategy: str, steps: int, seed: int,
                 run_dir: Path, spec: dict, resume: bool = False, progress: bool = True,
                 poll_s: float = 0.5, log=print, checkpoint_updates: int | None = None) -> dict:
    """Runs (or resumes) a training run in ``run_dir`` on the connected Ray; returns the summary.

    ``checkpoint_updates``: a resume's update count as its checkpoint holds it (what
    mtd.launch's check read; None: ``checkpoints/learner.json``'s, which is written after the
    checkpoint and so can lag it by one checkpoint after a kill between the two).

    Ctrl-C and SIGTERM are taken from the first step to the written summary: one that came
    while the actors started (a resume had already removed its old summary.json) or while
    the run wound down (a supervisor's repeated SIGTERM) ended the process with nothing
    written until the twenty-second session; now it stops the run as one in its loop does."""
    with _StopFlag() as flag:
        return _run_training(cfg, config_name, strategy, steps, seed, run_dir, spec, resume,
                             progress, poll_s, log, checkpoint_updates, flag)


def _run_training(cfg, config_name, strategy, steps, seed, run_dir, spec, resume, progress,
                  poll_s, log, checkpoint_updates, flag) -> dict:
    run_dir = Path(run_dir)
    t_start = time.time()
    # resumed runs keep their history, training and greedy evaluation alike (TensorBoard's
    # cumulative and rolling curves go on from the stored episodes instead of from zero);
    # read before anything is written or started, so that an unreadable line stops nothing
    try:
        tracker = runlog.EpisodeTracker.from_file(run_dir / runlog.STATS, "train",
                                                  spec["task_names"])
        eval_tracker = runlog.EpisodeTracker.from_file(run_dir / runlog.EVAL_STATS, "eval",
                                                       spec["task_names"])
    except runlog.RunDirError as exc:
        raise RunError(f"cannot continue the run: {exc}") from None
    eval_seen = len(eval_tracker)
    # what atomic writes of the run's files left when a kill fell between write and rename
    # (state.json is written every poll): removed, nothing else
    remove_stale_temps(run_dir, (STATE, runlog.SUMMARY, runlog.RUN_INFO))
    if resume:
        state = read_state(run_dir)
        updates = (_learner_updates(run_dir) if checkpoint_updates is None
                   else int(checkpoint_updates))
        log(f"resuming {run_dir} at {state['env_steps']} env steps, {updates} updates")
        # run.json follows the run: the config and budget it goes on with (so that the next
        # --resume starts from them, not from the first start's), and one entry per resume
        info = runlog.read_run_info(run_dir)
        resumes = [*info.get("resumes", []), {"time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                                               "env_steps": state["env_steps"],
                                               "updates": updates}]
        runlog.write_run_info(run_dir, {**info, "config": cfg, "steps": int(steps),
                                        "resumes": resumes})
        segment = len(resumes)
        # the previous segment's summary no longer describes the run (a report would call it
        # stopped, with old counts); the run writes a new one when it ends
        (run_dir / runlog.SUMMARY).unlink(missing_ok=True)
    else:
        make_dirs(run_dir)
        runlog.write_run_info(run_dir, runlog.make_run_info(
            strategy, seed, cfg, config_name, steps, spec["task_names"]))
        state, updates, segment = {"env_steps": 0}, 0, 0
    run = start_actors(cfg, spec, strategy, run_dir, seed, steps, state["env_steps"], updates,
                       segment, log=log)
    writer = bar = None  # (made in the try: a failure there still kills the actors)
    try:
        learner_ref = run.learner.run.remote()
        env_refs = [a.run.remote() for a in run.env_actors]
        env_of = {ref: i for i, ref in enumerate(env_refs)}
        watching = list(env_refs)  # env actors' tasks not yet finished
        failure, learner_failed, eval_error = None, False, None
        # the evaluator's task, watched: an error in it (or in its constructor on a restart) ended
        # greedy evaluation while summary.json said finished with no word of it
        eval_ref = run.evaluator.run.remote() if run.evaluator is not None else None
        lag = [0.0, 0]  # sum, count
        # a resume goes on from state.json's env steps: anything the last segment logged past
        # them (a kill between the scalars and state.json) is purged from TensorBoard's view
        writer = runlog.tb_writer(run_dir / runlog.TB_DIR, state["env_steps"])
        bar = _Progress(steps, state["env_steps"], progress)
        stopped_by_signal = False
        status = ray.get(run.coordinator.status.remote())
        last = (time.perf_counter(), status["env_steps"])
        fps = 0.0
        eval_file = (runlog.StatsWriter(run_dir / runlog.EVAL_STATS) if cfg.run.eval_every > 0
                     else contextlib.nullcontext())  # no eval.jsonl without greedy evaluation
        with runlog.StatsWriter(run_dir / runlog.STATS) as stats, eval_file as evals:

            def record(lines: list[dict]) -> list[dict]:
                train = []
                for line in lines:
                    if line.get("mode") == "eval":
                        evals.write(line)
                        eval_tracker.add(line)
                    else:
                        stats.write(line)
                        tracker.add(line)
                        train.append(line)
                return train

            try:
                while True:
                    done, _ = ray.wait([learner_ref], timeout=poll_s)
                    # An env actor's task that ends with an error (a shard refusing its episodes:
                    # a full disk, an unwritable directory) is not retried by Ray, which restarts
                    # dead actors only: stop the run and say why, rather than wait for steps that
                    # no actor takes.
                    ended, watching = (ray.wait(watching, num_returns=len(watching), timeout=0)
                                       if watching else ([], []))
                    for ref in ended:
                        try:
                            ray.get(ref)
                        except Exception as exc:
                            if failure is None:
                                failure = f"env actor {env_of[ref]} failed: {_first_line(exc)}"
                                log(f"\nstopping: {failure}")
                                ray.get(run.coordinator.stop.remote())
                    if (ended and not watching and failure is None
                            and not ray.get(run.coordinator.status.remote())["stopped"]
                            and _no_episode(run)):  # (a stop, e.g. Ctrl-C, also ends the actors)
                        # every env actor spent its share of the budget and returned, and no
                        # episode finished (their sends are done by then): the learner would wait
                        # for replay data forever, and the run with it
                        failure = ("no episode finished within the budget: every env actor took "
                                   "its steps first; raise --steps above env.length times the "
                                   "envs (run.num_env_actors x run.envs_per_actor), or lower "
                                   "env.length")
                        log(f"\nstopping: {failure}")
                        ray.get(run.coordinator.stop.remote())
                    if eval_ref is not None and ray.wait([eval_ref], timeout=0)[0]:
                        try:
                            ray.get(eval_ref)  # (it returns when the run stops or is done)
                        except Exception as exc:
                            eval_error = _first_line(exc)
                            log(f"\ngreedy evaluation failed: {eval_error}; training goes on, "
                                "summary.json names it (eval_error)")
                        eval_ref = None
                    status = ray.get(run.coordinator.status.remote())
                    lines = record(ray.get(run.coordinator.drain_episodes.remote()))
                    # against the learner's update count, as design section 8 defines the lag and
                    # the learner's own lag of replayed rows does (until the twentieth session the
                    # last published weights' version: up to run.broadcast_every - 1 too low)
                    lags = policy_lags([line.get("policy_version", 0) for line in lines],
                                       status["updates"])
                    lag[0] += float(lags.sum())
                    lag[1] += len(lags)
                    now = time.perf_counter()
                    if now - last[0] >= 1.0:
                        fps = (status["env_steps"] - last[1]) / (now - last[0])
                        last = (now, status["env_steps"])
                    scalars = tracker.scalars()
                    if lines:
                        _write_scalars(writer, run, status, scalars, fps, lags)
                    if len(eval_tracker) > eval_seen:
                        eval_seen = len(eval_tracker)
                        for key, value in eval_tracker.scalars().items():
                            writer.add_scalar(f"eval_greedy/{key}", value, status["env_steps"])
                    runlog.atomic_write_json(run_dir / STATE, {
                        "env_steps": status["env_steps"], "updates": status["updates"],
                        "episodes": len(tracker), "time": time.time()})
                    bar.update(status, fps, scalars)
                    if flag.event.is_set() and not status["stopped"]:
                        stopped_by_signal = True
                        log("\nstopping: waiting for the learner's final checkpoint ...")
                        ray.get(run.coordinator.stop.remote())
                    if done:
                        break
            except Exception as exc:  # the driver's own error: a full disk under stats.jsonl or
                # state.json, a dead coordinator. The run stops as for an actor's error (the
                # learner writes its final checkpoint, summary.json names the error) where the
                # exception used to kill every actor with nothing written
                failure = failure or f"the driver failed: {_first_line(exc)}"
                log(f"\nstopping: {failure}")
                with contextlib.suppress(Exception):
                    ray.get(run.coordinator.stop.remote(), timeout=60)
            try:
                learner_info = ray.get(learner_ref)
            except Exception as exc:  # an error in its run(), not a death (Ray restarts those)
                learner_info, learner_failed = {}, True
                failure = failure or f"the learner failed: {_first_line(exc)}"
                log(f"\nstopping: {failure}")
                ray.get(run.coordinator.stop.remote())  # the env actors wait on it otherwise
            actor_infos = []
            wait_s = (ENV_END_STOPPED_TIMEOUT_S if stopped_by_signal or failure
                      else ENV_END_TIMEOUT_S)
            _, late = (ray.wait(env_refs, num_returns=len(env_refs), timeout=wait_s)
                       if env_refs else ([], []))
            if late:  # never placed (see cpu_shortfall) or stuck: killed with the rest below
                log(f"\nenv actor(s) {sorted(env_of[ref] for ref in late)} had not returned "
                    f"{wait_s:g} s after the learner ended (never placed, for want of CPUs?): "
                    "left out of the summary")
            for ref in env_refs:
                if ref in late:
                    continue
                try:
                    actor_infos.append(ray.get(ref))
                except Exception as exc:
                    failure = failure or f"env actor {env_of[ref]} failed: {_first_line(exc)}"
            try:  # the last lines and counts (after a driver error, the same may fail again)
                record(ray.get(run.coordinator.drain_episodes.remote()))
                status = ray.get(run.coordinator.status.remote())
            except Exception as exc:
                failure = failure or f"the driver failed: {_first_line(exc)}"
            shard_stats, shard_failed = [], False
            for i, shard in enumerate(run.shards):
                # a shard whose restart failed in its constructor (a file where its directory
                # was) is dead for good: Ray does not restart a constructor's error
                try:
                    shard_stats.append(ray.get(shard.stats.remote()))
                except Exception as exc:
                    shard_failed = True
                    failure = failure or f"replay shard {i} failed: {_first_line(exc)}"
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
        run.kill()
    finished = status["env_steps"] >= steps and status["updates"] >= status["final_updates"]
    runlog.atomic_write_json(run_dir / STATE, {"env_steps": status["env_steps"],
                                               "updates": status["updates"],
                                               "episodes": len(tracker), "time": time.time()})
    summary = runlog.write_summary(
        run_dir, strategy=strategy, seed=seed, config=cfg, env_steps=status["env_steps"],
        updates=status["updates"], train_ratio_achieved=status["ratio"],
        train_ratio_target=status["target_ratio"],
        finished=finished and not stopped_by_signal and failure is None,
        wall_time_s=time.time() - t_start, task_names=spec["task_names"], steps=steps,
        learner_wait_fraction=learner_info.get("wait_fraction"),
        learner_updates_per_s=learner_info.get("updates_per_s"),
        learner_restored=learner_info.get("restored"),
        learner_threads=learner_info.get("torch_threads"),
        env_actor_nodes=sorted({a["node_id"] for a in actor_infos}),
        learner_node=learner_info.get("node_id"),
        policy_versions=[a["version"] for a in actor_infos],
        # replay figures only when every shard answered (a sum over some would mislead)
        replay_steps=None if shard_failed else sum(s["num_steps"] for s in shard_stats),
        replay_episodes=None if shard_failed else sum(s["num_episodes"] for s in shard_stats),
        replay_episodes_per_shard=None if shard_failed else [s["num_episodes"]
                                                             for s in shard_stats],
        shard_nodes=None if shard_failed else sorted({s.get("node_id") for s in shard_stats}
                                                     - {None}),
        replay_per_variation=None if shard_failed else _sum_dicts(s["per_variation"]
                                                                  for s in shard_stats),
        policy_lag_mean=lag[0] / lag[1] if lag[1] else None,
        weights_long_polls=status["weights_long_polls"],
        stopped_by_signal=stopped_by_signal, error=failure, eval_error=eval_error)
    if failure is not None:
        saved = ("its last periodic checkpoint (run.checkpoint_every) and summary.json were "
                 "kept" if learner_failed else "the learner's checkpoint and summary.json were "
                 "written")
        raise RunError(f"{failure} ({saved}; fix the cause and continue with --resume "
                       f"{run_dir})")
    return summary


def _sum_dicts(dicts) -> dict:
    out: dict = {}
    for d in dicts:
        for k, v in d.items():
            out[k] = out.get(k, 0) + v
    return out


def _write_scalars(writer, run: Run, status: dict, scalars: dict, fps: float, lags) -> None:
    step = status["env_steps"]
    for key, value in scalars.items():
        writer.add_scalar(key, value, step)
    writer.add_scalar("run/fps", fps, step)
    writer.add_scalar("run/updates", status["updates"], step)
    writer.add_scalar("run/train_ratio_achieved", status["ratio"], step)
    writer.add_scalar("run/train_ratio_target", status["target_ratio"], step)
    if len(lags):  # this round's finished episodes, by the rule of summary.json's mean
        writer.add_scalar("run/policy_lag_episodes", float(np.mean(lags)), step)
    learner = status.get("learner") or {}
    for key in ("policy_lag", "wait_fraction", "updates_per_s"):
        if key in learner:
            writer.add_scalar(f"learner/{key}", learner[key], step)
    try:
        shard_stats = ray.get([s.stats.remote() for s in run.shards], timeout=5)
    except Exception:  # a shard restarting: skip this round
        return
    writer.add_scalar("replay/steps", sum(s["num_steps"] for s in shard_stats), step)
    writer.add_scalar("replay/episodes", sum(s["num_episodes"] for s in shard_stats), step)
    for abbr, count in _sum_dicts(s["per_variation"] for s in shard_stats).items():
        writer.add_scalar(f"replay/samples_{abbr}", count, step)
