"""``python -m mtd.sweep``: the paper's protocol, every strategy x seed as one ``mtd.launch`` run.

    python -m mtd.sweep --strategies nr,fc,cpa,aa,ac,all --seeds 3 --steps 200000   # stage 1
    python -m mtd.sweep --strategies cpa,ac --seeds 3 --steps 1000000 \\
        --logdir runs/sweep-1m                                                      # stage 2

Each run is ``python -m mtd.launch --strategy S --seed N --steps X --config C --logdir
LOGDIR/S-seedN [--address A] [--set k=v ...]``, its output in ``LOGDIR/logs/S-seedN.log``.
Up to ``--parallel`` runs go at once and the rest wait in a queue (seed-major, so a partial
sweep has one seed of every strategy first). The default parallelism, when connected to a
cluster (``--address`` or ``RAY_ADDRESS``), is how many runs the cluster's CPUs and GPUs hold
now (see :func:`run_resources`); 1 otherwise. Pass ``--parallel`` for an autoscaling cluster,
whose workers are not up yet when the sweep starts.

The sweep is resumable: run the same command again. A finished run (``summary.json`` with
``finished: true``) is skipped, a started but unfinished one is continued with ``mtd.launch
--resume DIR``, and a run directory that holds a different run (another strategy, seed,
budget or config) stops the sweep before anything starts. Ctrl-C or SIGTERM is passed on to
the running launches as SIGTERM (each stops cleanly with a final checkpoint); the next sweep
resumes them. The sweep ends by writing the report (``mtd.report``) to ``LOGDIR/report``.

``MTD_SWEEP_LAUNCH`` (a command line) replaces ``python -m mtd.launch``; the tests use it.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib.util
import math
import os
import shlex
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Callable, Mapping, Sequence

from mtd import runlog
from mtd.cli import OneLineParser
from mtd.config import (ConfigError, config_to_dict, load_config, same_config,
                        steps_problem)

__all__ = ["SweepError", "RunSpec", "parse_strategies", "plan", "run_state", "run_resources",
           "parallel_from_resources", "launch_command", "run_sweep", "main"]

ENV_LAUNCH = "MTD_SWEEP_LAUNCH"
PAPER_STRATEGIES = "nr,fc,cpa,aa,ac,all"


class SweepError(ValueError):
    """Bad sweep input or a run directory in the way; the message says what to do."""


@dataclasses.dataclass
class RunSpec:
    strategy: str
    seed: int
    path: Path
    state: str = "new"  # new | resume | done
    proc: subprocess.Popen | None = None
    started: float = 0.0
    result: str = ""  # finished | failed: ... | stopped

    @property
    def name(self) -> str:
        return self.path.name


def _fallback_strategy(spec: str) -> str:
    """Reads a strategy without :mod:`mtd.replay` (design section 5), for older checkouts."""
    names = ("nr", "fc", "cpa", "aa", "ac", "all")
    abbrevs = ("NaNc", "FaNc", "NaFc", "FaFc", "PaNc", "PaFc")
    key = spec.strip()
    if key.lower() in names:
        return key.lower()
    lookup = {a.lower(): a for a in abbrevs}
    tokens = [t.strip() for t in key.split("+")]
    bad = [t for t in tokens if t.lower() not in lookup]
    if bad or not key:
        raise SweepError(f"unknown strategy {spec!r}; valid: names {', '.join(names)} or "
                         f"variations {', '.join(abbrevs)} joined by '+'")
    chosen = {lookup[t.lower()] for t in tokens}
    return "+".join(a for a in abbrevs if a in chosen)


def parse_strategies(text: str, warn: Callable[[str], None] | None = None) -> list[str]:
    """Comma-separated strategy specs -> canonical names (``mtd.replay.parse_strategy``),
    duplicates dropped, order kept. ``warn`` gets each warning line once (a custom set
    without PaFc), stderr by default."""
    if warn is None:
        def warn(line: str) -> None:
            print(line, file=sys.stderr)

    out: list[str] = []
    for spec in (s for s in text.split(",") if s.strip()):
        try:
            from mtd.replay.taxonomy import parse_strategy, strategy_name
        except ImportError:
            name = _fallback_strategy(spec)
        else:
            try:
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    name = strategy_name(parse_strategy(spec))
            except ValueError as exc:
                raise SweepError(str(exc)) from None
            if name not in out:  # a custom set without PaFc: said once, dry run too
                for w in caught:
                    warn(f"warning: {w.message}")
        if name not in out:
            out.append(name)
    if not out:
        raise SweepError("--strategies is empty; e.g. --strategies nr,fc,cpa,aa,ac,all")
    return out


def plan(strategies: Sequence[str], seeds: Sequence[int], logdir: Path) -> list[RunSpec]:
    """Seed-major list of runs, ``LOGDIR/<strategy>-seed<N>``."""
    return [RunSpec(s, n, Path(logdir) / f"{s}-seed{n}") for n in seeds for s in strategies]


def _differences(info: Mapping, spec: RunSpec, steps: int, config_name: str,
                 config: Mapping) -> list[str]:
    diffs = []
    from mtd.report import EXECUTION_KEYS, canonical_strategy

    if canonical_strategy(str(info["strategy"])) != spec.strategy:
        diffs.append(f"strategy {info['strategy']} (asked {spec.strategy})")
    if int(info["seed"]) != spec.seed:
        diffs.append(f"seed {info['seed']} (asked {spec.seed})")
    if int(info["steps"]) != steps:
        diffs.append(f"steps {info['steps']} (asked {steps})")
    if not same_config(config_name, str(info["config_name"])):
        diffs.append(f"config {info['config_name']} (asked {config_name})")
    # values the stored run.json has: a key it lacks (a run.json of an older version) is
    # not a difference
    for section, values in config.items():
        have = (info.get("config") or {}).get(section) or {}
        for key, value in values.items():
            if f"{section}.{key}" in EXECUTION_KEYS:  # how it runs (a resume takes --set)
                continue
            if key in have and _plain(have[key]) != _plain(value):
                diffs.append(f"{section}.{key}={have[key]!r} (asked {value!r})")
    return diffs


def _plain(value):
    """Config values as run.json holds them (tuples are JSON lists)."""
    return [_plain(v) for v in value] if isinstance(value, (list, tuple)) else value


def run_state(spec: RunSpec, steps: int, config_name: str, config: Mapping) -> str:
    """``new`` (no run yet), ``resume`` (started, not finished) or ``done``; raises
    :class:`SweepError` when the directory holds something else."""
    path = spec.path
    if not path.exists():
        return "new"
    if not runlog.is_run_dir(path):
        if path.is_dir() and not [p for p in path.iterdir() if p.name != "launch.lock"]:
            return "new"  # empty, or left by a launch that stopped before writing run.json
        raise SweepError(f"{path} exists but is not a run directory (no {runlog.RUN_INFO}); "
                         "move it away or use another --logdir")
    try:
        info = runlog.read_run_info(path, strategy=True)
        summary = runlog.read_summary(path)
    except runlog.RunDirError as exc:
        raise SweepError(f"{exc}; move the run away or use another --logdir") from None
    diffs = _differences(info, spec, steps, config_name, config)
    if diffs:
        raise SweepError(f"{path} holds a different run ({'; '.join(diffs)}); use another "
                         "--logdir")
    return "done" if summary and summary.get("finished") else "resume"


def run_resources(cfg) -> dict[str, float]:
    """What one run needs of a cluster: a CPU per env actor, ``run.learner_cpus`` CPUs and
    (when the cluster has GPUs) one GPU for the learner -- what ``mtd.runtime`` asks Ray for --
    plus a core per replay shard, which Ray schedules with 0 CPUs but which sample and relabel
    all the time. The driver (``mtd.launch`` itself) runs where it was started, uncounted."""
    run = cfg.run
    return {"CPU": float(run.num_env_actors + run.num_shards + run.learner_cpus), "GPU": 1.0,
            "env_cpus": float(run.num_env_actors + run.num_shards),
            "learner_cpus": float(run.learner_cpus)}


def parallel_from_resources(resources: Mapping[str, float], cfg) -> int:
    """Runs a cluster with ``resources`` (``ray.cluster_resources()``) holds at once (>= 1)."""
    need = run_resources(cfg)
    n = math.floor(resources.get("CPU", 0) / need["CPU"])
    if resources.get("GPU", 0) > 0:
        n = min(n, math.floor(resources["GPU"] / need["GPU"]))
    if "learner" in resources:
        n = min(n, math.floor(resources["learner"]))
    return max(1, n)


def _cluster_resources(address: str) -> dict[str, float]:
    try:
        import ray

        ray.init(address=address, logging_level="ERROR", log_to_driver=False)
        try:
            return dict(ray.cluster_resources())
        finally:
            ray.shutdown()
    except Exception as exc:  # ConnectionError, RuntimeError, ... from ray.init
        raise SweepError(f"cannot reach a Ray cluster at {address!r}: "
                         f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}; "
                         "start one or pass --parallel without --address") from None


def launch_command(spec: RunSpec, launch: Sequence[str], steps: int, config: str,
                   address: str | None, overrides: Sequence[str]) -> list[str]:
    cmd = list(launch)
    if spec.state == "resume":
        # the overrides go along: the stored run has the same values (run_state refuses
        # others) but for the execution keys (run.shard_resource, run.device, ...), which a
        # resume takes from them
        cmd += ["--resume", str(spec.path)]
    else:
        cmd += ["--strategy", spec.strategy, "--seed", str(spec.seed), "--steps", str(steps),
                "--config", config, "--logdir", str(spec.path)]
    for item in overrides:
        cmd += ["--set", item]
    if address:
        cmd += ["--address", address]
    return cmd


def _default_launch() -> list[str]:
    if os.environ.get(ENV_LAUNCH):
        return shlex.split(os.environ[ENV_LAUNCH])
    if importlib.util.find_spec("mtd.launch") is None:
        raise SweepError("mtd.launch is not available in this checkout; set "
                         f"{ENV_LAUNCH} to the launch command")
    return [sys.executable, "-m", "mtd.launch"]


def _tail(path: Path) -> str:
    try:
        lines = [l for l in path.read_text(errors="replace").splitlines() if l.strip()]
    except OSError:
        return ""
    return lines[-1][:200] if lines else ""


def _fmt_time(seconds: float) -> str:
    m, s = divmod(int(seconds), 60)
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


def run_sweep(strategies: Sequence[str] | str, seeds: int | Sequence[int], steps: int,
              config: str = "paper", logdir: str | Path = "runs/sweep",
              address: str | None = None, parallel: int | None = None,
              overrides: Sequence[str] = (), launch_cmd: Sequence[str] | None = None,
              report: bool = True, dry_run: bool = False, poll_s: float = 0.5,
              stop_timeout_s: float = 300.0, log: Callable[[str], None] = print) -> int:
    """Runs the sweep; returns the exit status (0 all finished, 1 some failed, 2 bad input,
    128 + signal when stopped by a signal). Raises :class:`SweepError` for bad input before
    anything is started or created.

    Progress lines go to ``log``; one that fails with an ``OSError`` is dropped, since the
    sweep must go on when its output does not (a closed ssh terminal answers EIO after the
    SIGHUP that stops the sweep; before the fifteenth session that error ended the sweep
    before it passed SIGTERM on, and its runs went on as orphans)."""
    log = _tolerant(log)
    names = parse_strategies(strategies if isinstance(strategies, str) else
                             ",".join(strategies), warn=log)
    seed_list = list(range(seeds)) if isinstance(seeds, int) else [int(s) for s in seeds]
    if not seed_list or (isinstance(seeds, int) and seeds < 1):
        raise SweepError(f"--seeds must be at least 1, got {seeds}")
    bad = [s for s in seed_list if not 0 <= s < 2**32]
    if bad:  # as mtd.launch's --seed: every run would exit 2
        raise SweepError(f"seeds must be in [0, 2**32) (--first-seed and --seeds), got "
                         f"{bad[0]}")
    if steps <= 0:
        raise SweepError(f"--steps must be positive, got {steps}")
    if parallel is not None and parallel < 1:
        raise SweepError(f"--parallel must be at least 1, got {parallel}")
    try:
        cfg = load_config(config, overrides)
    except ConfigError as exc:
        raise SweepError(str(exc)) from None
    problem = steps_problem(steps, cfg)
    if problem:  # as mtd.launch: every run would exit 2
        raise SweepError(problem)
    # the whole config a run of this sweep would have, against each stored run.json (an
    # edited YAML or a dropped --set is a different run too)
    asked_config = config_to_dict(cfg)
    launch = list(launch_cmd) if launch_cmd else _default_launch()
    logdir = Path(logdir)
    blocker = runlog.file_in_the_way(logdir)  # every run would fail to start
    if blocker is not None:
        raise SweepError(f"--logdir {str(logdir)!r}: {str(blocker)!r} is a file, not a "
                         "directory; give a directory (it is created when missing)")
    runs = plan(names, seed_list, logdir)
    for spec in runs:
        spec.state = run_state(spec, steps, str(config), asked_config)
    address = address or None
    cluster = address or os.environ.get("RAY_ADDRESS") or None
    if cluster == "local":  # every run starts its own embedded Ray
        cluster = None
    if parallel is None:
        parallel = parallel_from_resources(_cluster_resources(cluster), cfg) if cluster else 1
    todo = [r for r in runs if r.state != "done"]
    log(f"sweep: {len(runs)} runs ({', '.join(names)} x seeds {seed_list}), {steps:,} env "
        f"steps each, config {config}; {len(runs) - len(todo)} finished, "
        f"{sum(r.state == 'resume' for r in todo)} to resume, "
        f"{sum(r.state == 'new' for r in todo)} to start; {parallel} at a time")
    if dry_run:
        for spec in runs:
            cmd = launch_command(spec, launch, steps, str(config), address, overrides)
            log(f"  {spec.name}: {spec.state}" + ("" if spec.state == "done" else
                                                   f": {shlex.join(cmd)}"))
        return 0

    logs = logdir / "logs"
    try:  # nothing has started yet: a refusal (exit 2), not a traceback
        logs.mkdir(parents=True, exist_ok=True)
        _write_manifest(logdir, names, seed_list, steps, config, overrides, runs)
    except OSError as exc:
        raise SweepError(f"--logdir {str(logdir)!r}: cannot write there: "
                         f"{exc.strerror or exc}") from None
    stop = {"signal": 0}

    def on_signal(signum, frame):
        stop["signal"] = signum

    handlers = {}
    try:
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            handlers[sig] = signal.signal(sig, on_signal)
    except ValueError:  # not the main thread: no signal forwarding
        pass
    queue, running = list(todo), []
    total, t_sweep = len(todo), time.monotonic()
    try:
        while (queue or running) and not stop["signal"]:
            while queue and len(running) < parallel and not stop["signal"]:
                spec = queue.pop(0)
                cmd = launch_command(spec, launch, steps, str(config), address, overrides)
                logfile = logs / f"{spec.name}.log"
                try:
                    with open(logfile, "a") as f:
                        f.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} "
                                f"{shlex.join(cmd)}\n")
                        f.flush()
                        spec.proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT,
                                                     stdin=subprocess.DEVNULL,
                                                     start_new_session=True)
                except OSError as exc:  # a full disk, a folder where the log goes: this run
                    # fails, the others go on supervised (the error escaped the sweep, whose
                    # running runs, in sessions of their own, went on as orphans)
                    spec.result = f"failed: cannot start: {exc.strerror or exc}"
                    log(f"[{total - len(queue)}/{total}] {spec.name}: {spec.result}")
                    continue
                spec.started = time.monotonic()
                running.append(spec)
                log(f"[{total - len(queue)}/{total}] {spec.name}: "
                    f"{'resumed' if spec.state == 'resume' else 'started'} (log {logfile})")
            time.sleep(poll_s)
            for spec in [r for r in running if r.proc.poll() is not None]:
                running.remove(spec)
                _finish(spec, logs, log)
        if stop["signal"]:
            log(f"sweep: {signal.Signals(stop['signal']).name}: stopping {len(running)} "
                "run(s) cleanly (SIGTERM); run the same command again to resume")
            _stop(running, stop_timeout_s, logs, log)
    except BaseException:  # an error of the sweep's own: its runs are stopped, not orphaned
        _stop(running, stop_timeout_s, logs, _tolerant(log))
        with contextlib.suppress(OSError):
            _write_manifest(logdir, names, seed_list, steps, config, overrides, runs)
        raise
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    _write_manifest(logdir, names, seed_list, steps, config, overrides, runs)
    failed = [r for r in runs if r.result.startswith("failed")]
    finished = sum(r.state == "done" or r.result == "finished" for r in runs)
    log(f"sweep: {finished}/{len(runs)} runs finished, {len(failed)} failed, in "
        f"{_fmt_time(time.monotonic() - t_sweep)}")
    if report:
        _report(runs, logdir, steps, log)
    if stop["signal"]:
        return 128 + stop["signal"]
    return 1 if failed or finished < len(runs) else 0


def _tolerant(log: Callable[[str], None]) -> Callable[[str], None]:
    def say(text: str) -> None:
        try:
            log(text)
        except OSError:
            pass

    return say


def _finish(spec: RunSpec, logs: Path, log) -> None:
    rc = spec.proc.returncode
    took = _fmt_time(time.monotonic() - spec.started)
    try:
        summary = runlog.read_summary(spec.path)
    except runlog.RunDirError:
        summary = None
    if rc == 0 and summary and summary.get("finished"):
        spec.result = "finished"
        score = summary.get("overall_score")
        log(f"  {spec.name}: finished in {took}, {summary.get('env_steps', 0):,} env steps, "
            f"Overall {score:.2f}" if score is not None else f"  {spec.name}: finished")
    elif rc == 0 and summary and summary.get("stopped_by_signal") and not summary.get("error"):
        # stopped cleanly by a signal that reached the run before the sweep (``ray job stop``
        # signals both): its summary is written, --resume (or the same sweep) continues it
        spec.result = "stopped"
        log(f"  {spec.name}: stopped by a signal after {took}, "
            f"{summary.get('env_steps', 0):,} env steps; run the sweep again to resume it")
    else:
        why = f"exit {rc}" if rc else "exited 0 without a finished summary.json"
        spec.result = f"failed: {why}"
        log(f"  {spec.name}: FAILED ({why}) after {took}; see {logs / (spec.name + '.log')}: "
            f"{_tail(logs / (spec.name + '.log'))}")


def _stop(running: list[RunSpec], timeout_s: float, logs: Path, log) -> None:
    for spec in [r for r in running if r.proc.poll() is not None]:
        running.remove(spec)  # exited between the last poll and the signal: its own result
        _finish(spec, logs, log)
    for spec in running:
        try:
            os.killpg(spec.proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + timeout_s
    for spec in running:
        try:
            spec.proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log(f"  {spec.name}: did not stop within {timeout_s:.0f} s; killing it")
            try:
                os.killpg(spec.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            spec.proc.wait()
        spec.result = "stopped"


def _write_manifest(logdir: Path, names, seeds, steps, config, overrides, runs) -> None:
    runlog.atomic_write_json(logdir / "sweep.json", {
        "strategies": names, "seeds": seeds, "steps": steps, "config": str(config),
        "overrides": list(overrides),
        "runs": [{"name": r.name, "strategy": r.strategy, "seed": r.seed,
                  "state": r.state, "result": r.result} for r in runs]})


def _report(runs: Sequence[RunSpec], logdir: Path, steps: int, log) -> None:
    from mtd import report

    dirs = [r.path for r in runs if runlog.is_run_dir(r.path)]
    if not dirs:
        log("sweep: no run directories yet; no report")
        return
    try:
        data = report.write_report(dirs, logdir / "report", steps=steps,
                                   failed={r.path: r.result.partition("failed: ")[2]
                                           for r in runs if r.result.startswith("failed")})
    except (runlog.RunDirError, ValueError, OSError) as exc:  # the runs' results stand
        log(f"sweep: report failed: {exc}")
        return
    for warning in data["warnings"]:  # (a run failed early, counted as a seed, say)
        log(f"sweep: report warning: {warning.replace('`', '')}")
    log(f"sweep: report in {logdir / 'report' / 'report.md'}")


def _default_logdir() -> Path:
    """``runs/sweep`` beside mtd.launch's default runs: under ``$MTD_RUNS_DIR`` when set, under
    ``~/mtd-runs`` in a Ray job (whose working directory Ray deletes later)."""
    from mtd.launch import _default_runs_dir

    return Path(os.environ.get("MTD_RUNS_DIR") or _default_runs_dir()) / "sweep"


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog="python -m mtd.sweep", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--strategies", default=PAPER_STRATEGIES,
                        help=f"comma-separated names or custom '+' specs (default "
                             f"{PAPER_STRATEGIES})")
    parser.add_argument("--seeds", type=int, default=3, help="seeds per strategy (default 3)")
    parser.add_argument("--first-seed", type=int, default=0, help="first seed (default 0)")
    parser.add_argument("--steps", type=int, default=200_000,
                        help="env-step budget per run (default 200000, the paper's stage 1)")
    parser.add_argument("--config", default="paper", help="preset or YAML (default paper)")
    parser.add_argument("--logdir", default=None,
                        help="sweep folder (default runs/sweep; under $MTD_RUNS_DIR when set, "
                             "under ~/mtd-runs in a Ray job, as mtd.launch's runs)")
    parser.add_argument("--address", default=None, help="Ray cluster (else RAY_ADDRESS, else "
                                                        "each run starts an embedded Ray)")
    parser.add_argument("--parallel", type=int, default=None,
                        help="runs at once (default: what the cluster holds, 1 without one)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="config override passed to every run")
    parser.add_argument("--no-report", action="store_true", help="skip the final report")
    parser.add_argument("--dry-run", action="store_true",
                        help="print each run's state and command, start nothing")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        print(f"error: --seeds must be at least 1, got {args.seeds}", file=sys.stderr)
        return 2
    try:
        return run_sweep(args.strategies, range(args.first_seed, args.first_seed + args.seeds),
                         args.steps, args.config, args.logdir or _default_logdir(),
                         args.address, args.parallel,
                         args.overrides, report=not args.no_report, dry_run=args.dry_run)
    except SweepError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def _flush_or_drop_stdout() -> None:
    """Flushes stdout; if its reader is gone (a closed ssh terminal, a closed pipe), points
    it at /dev/null, so that the interpreter's own flush at exit does not fail and turn the
    sweep's exit status into 120."""
    try:
        sys.stdout.flush()
    except OSError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)


if __name__ == "__main__":
    status = main()
    _flush_or_drop_stdout()
    sys.exit(status)
