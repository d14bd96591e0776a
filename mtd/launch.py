"""``python -m mtd.launch``: start (or resume) an MT-Dreamer training run on Ray.

    python -m mtd.launch --strategy cpa                      # embedded local Ray, laptop preset
    python -m mtd.launch --strategy ac --config paper --steps 200000 --seed 1
    ray job submit --working-dir . -- python -m mtd.launch --strategy ac --config paper
    python -m mtd.launch --resume runs/ac-1-20261212-101500  # continue a stopped run

Every argument is checked before anything starts: a bad strategy, config key or value, a
non-positive budget, a negative seed, an address with no cluster behind it, or a ``--resume``
directory that is not a run (or whose ``run.json`` / ``state.json`` is damaged, whose
checkpoint is corrupt or does not fit the config, or that was started with another
``--config`` / ``--seed`` than given) gives a one-line error and exit status 2, and no run
directory is created. A run that fails once started (an actor's error) prints one line and
exits with status 1, after the learner's checkpoint and ``summary.json`` where it can.
"""

from __future__ import annotations

import argparse
import operator
import os
import socket
import sys
import time
import warnings
from pathlib import Path

from mtd import runlog
from mtd.cli import EXIT_USAGE, OneLineParser
from mtd.config import (ConfigError, apply_overrides, config_from_dict, load_config,
                        same_config, steps_problem)

EXIT_FAILED = 1
DEFAULT_CONFIG = "laptop"
MAX_SEED = 2**32  # seeds are 0 <= seed < 2**32


class UsageError(Exception):
    """A bad argument: printed as one line, exit status 2."""


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = OneLineParser(prog="python -m mtd.launch", description=__doc__,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--strategy", help="relabel strategy: nr, fc, cpa, aa, ac, all, or a custom "
                   "'+'-joined set of NaNc FaNc NaFc FaFc PaNc PaFc (required unless --resume)")
    p.add_argument("--config", default=None,
                   help="preset name (paper, laptop, test, tiny) or a YAML path (default: "
                   f"{DEFAULT_CONFIG}; a resumed run keeps its own)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set replay.batch=8 (repeatable)")
    p.add_argument("--steps", type=int, default=None,
                   help="env-step budget (default 200000, the paper's, whatever the preset; "
                   "a resumed run keeps its own unless given, and a larger one extends it)")
    p.add_argument("--seed", type=int, default=None,
                   help="seed, 0 <= seed < 2**32 (default 0; a resumed run keeps its own)")
    p.add_argument("--logdir", default=None,
                   help="run directory (default runs/<strategy>-<seed>-<time>: under "
                   "$MTD_RUNS_DIR when set, under ~/mtd-runs in a Ray job)")
    p.add_argument("--address", default=None,
                   help="Ray cluster address (else $RAY_ADDRESS, else an embedded local Ray)")
    p.add_argument("--resume", default=None, metavar="DIR", help="continue a stopped run")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p.parse_args(argv)


def _check_address(address: str) -> None:
    """Fails fast when nothing listens at a ``host:port`` address."""
    if address == "auto":
        return
    target = address.split("://", 1)[-1]
    host, _, port = target.rpartition(":")
    if not host or not port.isdigit():
        raise UsageError(f"--address {address!r} is not host:port, ray://host:port or auto")
    try:
        with socket.create_connection((host, int(port)), timeout=3):
            pass
    except OSError as exc:
        raise UsageError(f"no Ray cluster at {address!r} ({exc.strerror or exc}); start one "
                         "with `ray start --head` or leave --address and RAY_ADDRESS unset "
                         "for an embedded local Ray") from None


def _default_runs_dir() -> Path:
    """``runs/`` here; under Ray Jobs (whose working directory is a copy that Ray deletes
    later) ``~/mtd-runs`` on the node that runs the driver."""
    if "RAY_JOB_CONFIG_JSON_ENV_VAR" in os.environ:
        return Path.home() / "mtd-runs"
    return Path("runs")


def _check_resumed_replay(stored, cfg) -> None:
    """Refuses resume overrides that would drop or strand replay episodes already on disk.

    Each shard reopens ``shard_<i>/`` with capacity ``replay.capacity // run.num_shards`` and
    evicts (deletes) its oldest episodes beyond that, so a smaller capacity or more shards
    deletes stored episodes and fewer shards leaves whole directories unread.
    """
    old_n, new_n = stored.run.num_shards, cfg.run.num_shards
    if new_n != old_n:
        raise UsageError(f"run.num_shards={new_n} differs from the resumed run's {old_n}: its "
                         "episodes are stored per shard ("
                         + ("shard_0" if old_n == 1 else f"shard_0..shard_{old_n - 1}") + "); "
                         f"resume with run.num_shards={old_n}")
    old_c, new_c = stored.replay.capacity, cfg.replay.capacity
    if new_c < old_c:
        raise UsageError(f"replay.capacity={new_c} is below the resumed run's {old_c}: "
                         "reopening the shards would delete stored episodes; keep it at "
                         f"{old_c} or more")


def _same_strategy(given: str, stored: str) -> bool:
    """Two spellings of one strategy (``CPA`` and ``cpa``, ``PaFc+NaFc`` and ``NaFc+PaFc``)."""
    from mtd.report import canonical_strategy

    return canonical_strategy(given) == canonical_strategy(stored)


def _finished(run_dir: Path) -> bool:
    """Whether the run's summary.json says it finished (a damaged one: not finished)."""
    try:
        summary = runlog._read_json(run_dir / "summary.json")
    except (runlog.RunDirError, OSError):
        return False
    return isinstance(summary, dict) and summary.get("finished") is True


def prepare(args: argparse.Namespace) -> dict:
    """Validates every argument; returns what the run needs. Raises :class:`UsageError`."""
    from mtd.replay import training_strategy

    if args.steps is not None and args.steps <= 0:
        raise UsageError(f"--steps must be a positive number of env steps, got {args.steps}")
    if args.seed is not None and not 0 <= args.seed < MAX_SEED:
        raise UsageError(f"--seed must be an integer in [0, 2**32), got {args.seed}")
    warned: list[str] = []
    if args.resume:
        run_dir = Path(args.resume)
        if not run_dir.exists():
            raise UsageError(f"--resume {str(run_dir)!r} does not exist; give a directory "
                             "that mtd.launch created")
        if not runlog.is_run_dir(run_dir):
            raise UsageError(f"--resume {str(run_dir)!r} is not a run directory (it has no "
                             f"{runlog.RUN_INFO}); give a directory that mtd.launch created")
        try:
            info = runlog.read_run_info(run_dir, strategy=True)
            state = runlog._read_json(run_dir / "state.json")  # the driver reads them once
            learner = runlog._read_json(run_dir / runlog.CHECKPOINT_DIR / "learner.json")
        except runlog.RunDirError as exc:  # run.json's values too (runlog.read_run_info)
            raise UsageError(f"--resume {str(run_dir)!r}: {exc}") from None
        # the counters the driver reads once Ray is up: refused here, not as a traceback there
        for name, data, keys in (("state.json", state, ("env_steps", "updates")),
                                 ("learner.json", learner, ("updates",))):
            for key in keys:  # (_read_json refused a file that is not a JSON object)
                value = (data or {}).get(key, 0)
                if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                    raise UsageError(f"--resume {str(run_dir)!r}: {name}'s {key} is "
                                     f"{value!r}, not a count")
        taken = (state or {}).get("env_steps", 0)
        if args.steps is not None and args.steps <= taken:
            raise UsageError(f"--steps {args.steps} is not above the {taken} env steps the "
                             "resumed run has taken; leave it out to go on to the run's "
                             "budget, or give a larger one to extend the run")
        if args.steps is None and taken >= int(info["steps"]) and _finished(run_dir):
            # (a run stopped at its budget before its summary said so is resumed: that writes
            # its final summary and checkpoint, which is how a sweep completes it)
            raise UsageError(f"--resume {str(run_dir)!r}: the run has taken {taken} env steps "
                             f"of its budget of {info['steps']}, so it is finished; give "
                             f"--steps above {taken} to extend it")
        given = {"--strategy": (args.strategy, info["strategy"], _same_strategy),
                 "--config": (args.config, info["config_name"], same_config),
                 "--seed": (args.seed, int(info["seed"]), operator.eq)}
        for flag, (value, stored_value, same) in given.items():
            if value is not None and not same(value, stored_value):
                raise UsageError(f"{flag} {value!r} differs from the resumed run's "
                                 f"{stored_value!r}; leave it out when resuming (change config "
                                 "keys with --set)")
        if args.logdir and Path(args.logdir).resolve() != run_dir.resolve():
            raise UsageError(f"--logdir {args.logdir!r} differs from --resume {str(run_dir)!r}: "
                             "a resumed run stays in its directory; leave --logdir out")
        try:
            stored = config_from_dict(info["config"])
        except ConfigError as exc:  # the stored config, not the user's --set
            raise UsageError(f"--resume {str(run_dir)!r}: {runlog.RUN_INFO}'s config: "
                             f"{exc}") from None
        try:
            cfg = apply_overrides(stored, args.set)
        except ConfigError as exc:
            raise UsageError(str(exc)) from None
        _check_resumed_replay(stored, cfg)
        strategy, seed = info["strategy"], int(info["seed"])
        steps = args.steps or int(info["steps"])
        config_name = info["config_name"]
    else:
        if not args.strategy:
            raise UsageError("--strategy is required (nr, fc, cpa, aa, ac, all, or a custom "
                             "'+'-joined set such as PaFc+NaFc)")
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                training_strategy(args.strategy)
        except ValueError as exc:
            raise UsageError(" ".join(str(exc).split())) from None
        # a custom set without PaFc: one line, not Python's warning format, once every check
        # has passed (main prints them; a refused launch prints its error only)
        warned = [f"warning: {w.message}" for w in caught]
        config_name = str(DEFAULT_CONFIG if args.config is None else args.config)
        try:
            cfg = load_config(config_name, args.set)
        except ConfigError as exc:
            raise UsageError(str(exc)) from None
        strategy, seed, steps = args.strategy, args.seed or 0, args.steps or 200_000
        if args.logdir:
            run_dir = Path(args.logdir)
            if "RAY_JOB_CONFIG_JSON_ENV_VAR" in os.environ and not run_dir.is_absolute():
                warned.append(f"warning: --logdir {args.logdir!r} is relative: under Ray Jobs "
                              "it lands in the job's copy of the working directory, which "
                              "Ray deletes later; give an absolute path (on shared storage)")
        else:
            base = Path(os.environ.get("MTD_RUNS_DIR") or _default_runs_dir())
            safe = strategy.replace("+", "_")
            run_dir = base / f"{safe}-{seed}-{time.strftime('%Y%m%d-%H%M%S')}"
        if runlog.is_run_dir(run_dir):
            raise UsageError(f"--logdir {str(run_dir)!r} already holds a run; continue it with "
                             f"--resume {run_dir} or pick another directory")
        blocker = runlog.file_in_the_way(run_dir)
        if blocker is not None:
            raise UsageError(f"--logdir {str(run_dir)!r}: {str(blocker)!r} is a file, not a "
                             "directory; pick another directory")
        stray = sorted(p.name for p in run_dir.iterdir() if p.name != LOCK) \
            if run_dir.is_dir() else []
        if stray:  # a learner would load a stray checkpoint, shards adopt or evict episodes
            raise UsageError(f"--logdir {str(run_dir)!r} exists but is not a run directory "
                             f"(no {runlog.RUN_INFO}; it holds {', '.join(stray[:3])}"
                             f"{', ...' if len(stray) > 3 else ''}); move it away or pick "
                             "another directory")
    problem = steps_problem(steps, cfg, "--steps" if args.steps is not None
                            else f"the resumed run's budget ({runlog.RUN_INFO}'s steps)")
    if problem:
        raise UsageError(problem)
    address = args.address or os.environ.get("RAY_ADDRESS") or None
    if address == "local":  # Ray's name for a new local instance: the embedded Ray, sized
        address = None      # and checked for CUDA as without an address (mtd.sweep passes it)
    if address:
        _check_address(address)
    return {"cfg": cfg, "strategy": strategy, "seed": seed, "steps": steps,
            "run_dir": run_dir.resolve(), "config_name": config_name, "address": address,
            "resume": bool(args.resume), "warnings": warned,
            "stored_cfg": stored if args.resume else None}


SPEC_KEYS = ("num_tasks", "task_names", "num_actions", "image_shape")


def _check_resumed_env(plan: dict, spec: dict) -> None:
    """A resume's ``--set env.*`` must leave the env's tasks, actions and image shape as
    stored: replay's episodes (and the checkpoint, when there is one) hold them. Checked
    before the driver rewrites run.json, which it does first; without a checkpoint nothing
    else would catch it until every episode sent to replay was refused."""
    from mtd.loop import env_spec

    stored = plan.get("stored_cfg")
    if stored is None or stored.env == plan["cfg"].env:
        return
    before = env_spec(stored)
    diffs = [f"{k} {spec[k]!r} (stored {before[k]!r})" for k in SPEC_KEYS
             if spec[k] != before[k]]
    if diffs:
        raise UsageError(f"--resume: the env overrides change {'; '.join(diffs)}; the run's "
                         "replay holds episodes of the stored env: leave those env keys as "
                         "stored")


def _connect(address: str | None, cfg) -> bool:
    """Connects to the cluster or starts an embedded one; True when embedded."""
    import ray

    if address:
        try:
            ray.init(address=address, log_to_driver=False)
        except Exception as exc:  # ConnectionError and friends
            raise UsageError(f"could not connect to the Ray cluster at {address!r}: "
                             f"{' '.join(str(exc).split())[:300]}") from None
        if (cfg.run.precision == "fp16" and cfg.run.device != "cuda"
                and not ray.cluster_resources().get("GPU")):
            # run.device auto places the learner by the GPUs there now: on a CPU, which has no
            # fp16 path (the learner failed in its constructor, after every actor started)
            ray.shutdown()
            raise UsageError(f"run.precision is fp16, but the Ray cluster at {address!r} has no "
                             "GPU now, so run.device auto puts the learner on a CPU, which "
                             "cannot run fp16; use run.precision auto, bf16 or fp32, or "
                             "run.device=cuda for a cluster that starts GPU nodes on demand")
        return False
    need = cfg.run.num_env_actors + cfg.run.learner_cpus  # (CUDA: _check_embedded_device)
    # one node: a run.shard_resource it lacked would have left the shards unplaced for ever
    resources = {cfg.run.shard_resource: 100.0} if cfg.run.shard_resource else None
    ray.init(address="local", num_cpus=max(need, os.cpu_count() or 1), include_dashboard=False,
             log_to_driver=False, resources=resources)
    return True


def _check_embedded_device(cfg) -> None:
    """The embedded Ray's learner runs on this machine: CUDA asked for must be here. Checked
    before the run directory is locked (a refused resume left its launch.lock behind)."""
    if cfg.run.device == "cuda" or cfg.run.precision == "fp16":
        import torch

        if not torch.cuda.is_available():
            what = "run.device is cuda" if cfg.run.device == "cuda" else "run.precision is fp16"
            raise UsageError(f"{what}, but this machine has no CUDA GPU for the embedded Ray; "
                             "use run.device=auto or cpu (precision auto, bf16 or fp32), or "
                             "--address a cluster with GPU nodes")


def _check_checkpoint(plan: dict, spec: dict) -> int:
    """A resumed run's checkpoint must load into the agent its config builds: checked here,
    before Ray starts, rather than by a learner that would fail to construct. Returns its
    update count, the one the learner restores (0 without a checkpoint); learner.json's can
    lag it by a checkpoint when a kill fell between the two writes."""
    from mtd.model.checkpoint import check_file
    from mtd.runtime.actors import CHECKPOINT

    path = plan["run_dir"] / runlog.CHECKPOINT_DIR / CHECKPOINT
    if not path.exists():  # (a directory there is refused by check_file)
        return 0  # stopped before its first checkpoint: the learner starts afresh
    try:
        return check_file(path, plan["cfg"].model, spec["num_tasks"], spec["num_actions"],
                          spec["image_shape"])
    except ValueError as exc:
        raise UsageError(f"--resume: {exc}") from None


LOCK = "launch.lock"


def _lock_run_dir(plan: dict):
    """Holds ``run_dir/launch.lock`` (an flock) for the process's life, so that two launches
    (two sweeps on one logdir, a --resume while the run still goes) never write one run
    directory; taken before Ray starts. Returns the open lock file. Raises
    :class:`UsageError` when another holds it."""
    import fcntl

    from mtd.atomic import make_dirs

    missing = [d for d in (plan["run_dir"], *plan["run_dir"].parents) if not d.exists()]
    plan["made_dirs"] = missing  # innermost first: what _unlock removes again
    try:
        run_dir = make_dirs(plan["run_dir"])
    except OSError as exc:  # no permission, a read-only or full file system
        for d in missing:
            if d.is_dir():
                d.rmdir()
        raise UsageError(f"cannot create the run directory {str(plan['run_dir'])!r}: "
                         f"{exc.strerror or exc}") from None
    plan["made_lock"] = not (run_dir / LOCK).exists()  # _unlock removes it again
    f = open(run_dir / LOCK, "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        holder = f.read().strip() or "another process"
        f.close()
        raise UsageError(f"{str(run_dir)!r} is in use by another mtd.launch ({holder}); wait "
                         "for it to end or stop it first") from None
    if not plan["resume"] and runlog.is_run_dir(run_dir):  # made since prepare looked
        f.close()
        raise UsageError(f"--logdir {str(run_dir)!r} already holds a run; continue it with "
                         f"--resume {run_dir} or pick another directory")
    f.seek(0)
    f.truncate()
    f.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
    f.flush()
    return f


def _unlock(lock, plan: dict) -> None:
    """Releases the lock of a launch that stops before its run starts: the lock file goes when
    this launch made it, and so do the directories it made for the run (no run directory is
    left; a refused resume leaves its run directory as it was)."""
    lock.close()
    if plan.get("made_lock"):
        (plan["run_dir"] / LOCK).unlink(missing_ok=True)
    for d in plan.get("made_dirs") or ():
        try:
            d.rmdir()
        except OSError:
            return  # something else was written there meanwhile: leave it


LEARNER_BYTES_PER_PARAMETER = 16  # float32 weights, gradients and Adam's two moments


def _check_networks(cfg, spec: dict, embedded: bool) -> None:
    """Builds the agent's networks on PyTorch's meta device (no memory, no init), so that
    their own checks (the image size against the encoder and decoder kernels) refuse a config
    here, not in the learner after Ray and the actors have started. On the embedded Ray the
    learner runs on this machine: a model whose weights, gradients and Adam moments alone
    pass its memory is refused too (``model.deter=100000`` with the paper preset: 31 billion
    parameters, 460 GiB; it was an out-of-memory kill in the learner)."""
    import torch

    from mtd.model.agent import build_networks

    try:
        with torch.device("meta"):
            nets = build_networks(cfg, spec["num_tasks"], spec["num_actions"],
                                  spec["image_shape"])
    except (ValueError, RuntimeError, OverflowError) as exc:  # RuntimeError: sizes too big
        raise UsageError(f"the config's model: {' '.join(str(exc).split())[:300]}") from None
    params = sum(p.numel() for net in nets for p in net.parameters())
    need, have = params * LEARNER_BYTES_PER_PARAMETER, _machine_memory()
    if embedded and have and need > have:
        m = cfg.model
        raise UsageError(
            f"the config's model has {params:,} parameters: their weights, gradients and Adam "
            f"moments alone take {need / 2**30:.1f} GiB, more than this machine's "
            f"{have / 2**30:.1f} GiB (model.deter={m.deter}, model.hidden={m.hidden}, "
            f"model.mlp_units={m.mlp_units}, model.cnn_depth={m.cnn_depth}); lower them, or "
            "run on a cluster (--address) with a bigger learner node")


def _machine_memory() -> int:
    """This machine's physical memory in bytes (0 where the OS does not say)."""
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return 0


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        plan = prepare(args)
        from mtd.loop import env_spec

        try:
            spec = env_spec(plan["cfg"])  # builds an env: its own checks (size for the room)
        except (ValueError, OverflowError, MemoryError) as exc:
            raise UsageError(f"the config's env: {' '.join(str(exc).split())}") from None
        _check_networks(plan["cfg"], spec, embedded=not plan["address"])
        if plan["resume"]:
            _check_resumed_env(plan, spec)
            plan["checkpoint_updates"] = _check_checkpoint(plan, spec)
        if not plan["address"]:
            _check_embedded_device(plan["cfg"])
        for line in plan["warnings"]:
            print(line, file=sys.stderr)
        lock = _lock_run_dir(plan)  # before Ray starts, which takes seconds to minutes
        try:
            embedded = _connect(plan["address"], plan["cfg"])
        except BaseException:
            _unlock(lock, plan)
            raise
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    import ray

    from mtd.runtime.driver import RunError, run_training

    try:
        where = "embedded local Ray" if embedded else f"Ray cluster {plan['address']}"
        print(f"run {plan['run_dir']}: strategy {plan['strategy']}, config "
              f"{plan['config_name']}, {plan['steps']} env steps, seed {plan['seed']}, {where}")
        summary = run_training(plan["cfg"], plan["config_name"], plan["strategy"],
                               plan["steps"], plan["seed"], plan["run_dir"], spec,
                               resume=plan["resume"], progress=not args.no_progress,
                               checkpoint_updates=plan.get("checkpoint_updates"))
    except RunError as exc:
        print(f"\nerror: {exc}", file=sys.stderr)
        return EXIT_FAILED
    finally:
        ray.shutdown()
        lock.close()
    _print_summary(summary, spec["task_names"])
    return 0


def _print_summary(summary: dict, task_names) -> None:
    import numpy as np

    print(f"\n{summary['env_steps']} env steps, {summary['updates']} updates, train ratio "
          f"{summary['train_ratio_achieved']:.4f} (target {summary['train_ratio_target']:.4f}), "
          f"{summary['episodes']} episodes, {'finished' if summary['finished'] else 'stopped'}")
    if summary["episodes"]:
        from mtd.demo import print_table

        print_table({
            "overall_rates": np.array([summary["overall_rates"][n] for n in task_names]),
            "assigned_rates": np.array([summary["assigned_rates"][n] for n in task_names]),
            "overall_score": summary["overall_score"], "assigned_score": summary["assigned_score"],
            "episodes": summary["episodes"]}, names=task_names)


if __name__ == "__main__":
    sys.exit(main())
