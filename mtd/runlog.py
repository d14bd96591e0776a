"""The run directory: what a run writes and what ``mtd.report`` and ``mtd.sweep`` read.

Layout of a run directory (design sections 8 and 9)::

    run.json        what was started: strategy, seed, config, budget, task names (atomic)
    summary.json    where it ended: counters, scores, per-task rates, finished flag (atomic)
    stats.jsonl     one line per finished *training* episode, append-only
    eval.jsonl      one line per greedy evaluation episode, same format, mode "eval"
    tb/             TensorBoard event files
    checkpoints/    learner checkpoints
    replay/         replay shard persistence

A ``stats.jsonl`` line is Crafter's ``Recorder`` format (``length``, ``reward``,
``achievement_<name>`` counts) so Crafter's analysis scripts read our runs, plus the
assignment information and where the episode sits in the run::

    {"length": 163, "reward": 1.1, "achievement_collect_coal": 0, ..., "achievement_wake_up": 1,
     "assigned": ["wake_up", "collect_wood"], "completed": ["wake_up"],
     "completed_while_assigned": ["wake_up"], "env_step": 48210, "policy_version": 712,
     "time": 1765551234.5, "mode": "train"}

``assigned``, ``completed`` and ``completed_while_assigned`` are task names computed with
:func:`mtd.metrics.episode_summary`; ``env_step`` is the run's aggregate env-step count when the
episode ended (the x axis of every curve and the cut of ``--steps``). One process writes a
given file. A kill can leave at most a torn last line: readers ignore an unterminated last line
and :class:`StatsWriter` cuts it off before appending again.

Every score computed from these files goes through :mod:`mtd.metrics`
(:func:`summaries_from_stats` turns lines back into its episode summaries).
"""

from __future__ import annotations

import collections
import json
import math
import os
import time
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from mtd import metrics
from mtd.atomic import atomic_write_bytes, fsync_dir, make_dirs
from mtd.tasks import TASKS

__all__ = [
    "RUN_INFO", "SUMMARY", "STATS", "EVAL_STATS", "TB_DIR", "CHECKPOINT_DIR", "REPLAY_DIR",
    "FORMAT_VERSION", "RUN_INFO_KEYS", "SUMMARY_KEYS", "RunDirError",
    "episode_stats", "StatsWriter", "read_stats", "filter_stats", "summaries_from_stats",
    "EpisodeTracker",
    "make_run_info", "write_run_info", "read_run_info", "write_summary", "read_summary",
    "is_run_dir", "atomic_write_json", "tb_writer",
]

RUN_INFO = "run.json"
SUMMARY = "summary.json"
STATE = "state.json"  # the driver's live counters (env steps, updates), every poll
STATS = "stats.jsonl"
EVAL_STATS = "eval.jsonl"
TB_DIR = "tb"
CHECKPOINT_DIR = "checkpoints"
REPLAY_DIR = "replay"

FORMAT_VERSION = 1
RUN_INFO_KEYS = ("strategy", "seed", "config", "config_name", "steps", "task_names", "created")
SUMMARY_KEYS = (
    "strategy", "seed", "config", "env_steps", "updates", "train_ratio_achieved",
    "train_ratio_target", "episodes", "overall_score", "assigned_score", "overall_rates",
    "assigned_rates", "finished", "wall_time_s",
)
_ACH = "achievement_"
MODES = ("train", "eval")  # a stats line's mode: training episodes, greedy evaluation
_RESERVED = ("length", "reward", "assigned", "completed", "completed_while_assigned",
             "env_step", "policy_version", "time", "mode")


class RunDirError(ValueError):
    """A path is not a run directory, or one of its files is malformed."""


# -- stats lines -------------------------------------------------------------------------------

def episode_stats(record: Mapping[str, np.ndarray], achievements: Mapping[str, int] | None,
                  task_names: Sequence[str], env_step: int, policy_version: int,
                  extra: Mapping[str, Any] | None = None, mode: str = "train") -> dict:
    """One ``stats.jsonl`` line for a finished episode record (see the module docstring).

    ``achievements`` is Crafter's final ``info["achievements"]`` (counts per achievement); when
    it is None the counts are 1/0 from the record's completions. ``task_names`` names the K
    tasks of the record in index order. ``extra`` adds keys (not the reserved ones nor
    ``achievement_*``). ``mode`` is ``"train"`` or ``"eval"`` (greedy evaluation episodes).
    """
    names = list(task_names)
    summary = metrics.episode_summary(record)
    k = len(summary["completed"])
    if len(names) != k:
        raise ValueError(f"task_names has {len(names)} names but the record has {k} tasks")
    if mode not in MODES:
        raise ValueError(f"mode must be 'train' or 'eval', got {mode!r}")
    line: dict[str, Any] = {"length": int(summary["length"]),
                            "reward": round(float(summary["reward"]), 4)}
    if achievements is not None:
        missing = [n for n in names if n not in achievements]
        if missing:
            raise ValueError(f"achievements lacks task(s) {missing}")
        for key, value in achievements.items():
            line[_ACH + key] = int(value)
    else:
        for name, done in zip(names, summary["completed"]):
            line[_ACH + name] = int(bool(done))
    for key in ("assigned", "completed", "completed_while_assigned"):
        line[key] = [n for n, flag in zip(names, summary[key]) if flag]
    line["env_step"] = int(env_step)
    line["policy_version"] = int(policy_version)
    line["time"] = round(time.time(), 3)
    line["mode"] = mode
    for key, value in (extra or {}).items():
        if key in _RESERVED or key.startswith(_ACH):
            raise ValueError(f"extra key {key!r} is reserved by the stats line format")
        line[key] = value
    return line


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


class StatsWriter:
    """Append-only JSON-lines writer: one ``write`` system call per line, nothing buffered.

    A line is on its way to disk as soon as :meth:`write` returns, so a killed process loses at
    most the line it was writing. On open, an unterminated last line (a torn write) is cut off
    so that appending after a restart never glues two lines together. ``fsync=True`` also
    syncs every line (power loss); :meth:`close` always syncs.
    """

    def __init__(self, path: str | os.PathLike, fsync: bool = False):
        self.path = Path(path)
        make_dirs(self.path.parent)
        self._fsync = fsync
        new = not self.path.exists()
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_APPEND, 0o644)
        if new:
            fsync_dir(self.path.parent)
        _cut_torn_tail(self._fd)
        self.lines = 0

    def write(self, line: Mapping[str, Any]) -> None:
        if self._fd is None:
            raise ValueError(f"StatsWriter for {self.path} is closed")
        data = (json.dumps(dict(line), default=_json_default, allow_nan=False) + "\n").encode()
        view = memoryview(data)
        start = os.lseek(self._fd, 0, os.SEEK_END)
        try:
            while view:
                view = view[os.write(self._fd, view):]
        except BaseException:  # a part written before a full disk: the next line would
            try:               # have been glued to it, and read_stats refused the file
                os.ftruncate(self._fd, start)
            except OSError:
                pass
            raise
        if self._fsync:
            os.fsync(self._fd)
        self.lines += 1

    def close(self) -> None:
        if self._fd is not None:
            os.fsync(self._fd)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "StatsWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _cut_torn_tail(fd: int) -> None:
    size = os.fstat(fd).st_size
    if size == 0:
        return
    end = size
    while end > 0:  # find the last newline, reading backwards in blocks
        start = max(0, end - 65536)
        block = os.pread(fd, end - start, start)
        idx = block.rfind(b"\n")
        if idx >= 0:
            keep = start + idx + 1
            break
        end = start
    else:
        keep = 0
    if keep != size:
        os.ftruncate(fd, keep)


def read_stats(path: str | os.PathLike,
               task_names: Sequence[str] | None = None) -> list[dict]:
    """The lines of a ``stats.jsonl`` / ``eval.jsonl`` file ([] when it does not exist).

    An unterminated last line (a writer killed mid-line) is ignored; a malformed complete line
    raises :class:`RunDirError` naming the file and line number, as does, with ``task_names``
    (the run's), a line naming a task that is not one of them.
    """
    path = Path(path)
    known = None if task_names is None else set(task_names)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return []
    lines = data.split(b"\n")
    lines.pop()  # the part after the last newline: empty, or a torn line
    out = []
    for number, raw in enumerate(lines, 1):
        if not raw.strip():
            continue
        try:
            obj = json.loads(raw)
        except ValueError as exc:
            raise RunDirError(f"{path}:{number}: not a JSON line ({exc})") from None
        if not isinstance(obj, dict) or "length" not in obj:
            raise RunDirError(f"{path}:{number}: not an episode stats line")
        problem = _line_problem(obj)
        if not problem and known is not None:
            problem = _unknown_task(obj, known, task_names)
        if problem:
            raise RunDirError(f"{path}:{number}: {problem}")
        out.append(obj)
    return out


def _unknown_task(line: Mapping[str, Any], known: "set[str] | Mapping[str, int]",
                  task_names: Sequence[str]) -> str:
    for key in ("completed", "assigned", "completed_while_assigned"):
        for name in line.get(key, ()):
            if name not in known:
                return (f"stats line names task {name!r} in {key}, not one of the run's "
                        f"{len(known)} tasks ({', '.join(list(task_names)[:3])}, ...)")
    return ""


def _line_problem(line: Mapping[str, Any]) -> str:
    """What makes a stats line unusable by the scores ('' when nothing)."""
    def number(value, integral):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        try:  # an int past float's range raised OverflowError through report and resume
            return math.isfinite(value) and (not integral or float(value).is_integer())
        except OverflowError:
            return False

    for key, integral, required in (("length", True, True), ("reward", False, True),
                                    ("env_step", True, False)):
        if key not in line:
            if required:
                return f"stats line lacks {key!r}"
            continue
        if not number(line[key], integral) or (integral and line[key] < 0):
            return f"stats line has {key}={line[key]!r}; expected a finite " + \
                ("integer >= 0" if integral else "number")
    if line.get("mode", "train") not in MODES:
        return f"stats line has mode={line['mode']!r}; expected one of {', '.join(MODES)}"
    for key, value in line.items():
        if key.startswith(_ACH) and not (number(value, True) and value >= 0):
            return f"stats line has {key}={value!r}; expected a count (an integer >= 0)"
    for key in ("completed", "assigned", "completed_while_assigned"):
        value = line.get(key, [])
        if not isinstance(value, list) or not all(isinstance(n, str) for n in value):
            return f"stats line has {key}={value!r}; expected a list of task names"
    return ""


def summaries_from_stats(lines: Iterable[Mapping[str, Any]],
                         task_names: Sequence[str] = TASKS) -> list[dict]:
    """:func:`mtd.metrics.episode_summary`-style dicts from stats lines, tasks in ``task_names``
    order, so ``metrics.scores(summaries_from_stats(read_stats(p)))`` scores a run.

    Lines without assignment information (Crafter's own ``stats.jsonl``) count a task completed
    when its achievement count is at least 1, and as never assigned.
    """
    index = {name: j for j, name in enumerate(task_names)}
    k = len(index)
    out = []
    for line in lines:
        flags = {key: np.zeros(k, bool) for key in ("completed", "assigned",
                                                     "completed_while_assigned")}
        if "completed" in line:
            keys = ("completed", "assigned", "completed_while_assigned")
        else:
            keys = ("assigned", "completed_while_assigned")
            for j, name in enumerate(task_names):
                flags["completed"][j] = line.get(_ACH + name, 0) >= 1
        problem = _unknown_task(line, index, task_names)  # (read_stats names file and line)
        if problem:
            raise RunDirError(f"episode {len(out) + 1}: {problem}")
        for key in keys:
            for name in line.get(key, ()):
                flags[key][index[name]] = True
        out.append({**flags, "length": int(line["length"]), "reward": float(line["reward"])})
    return out


def filter_stats(lines: Iterable[Mapping[str, Any]], steps: int | None = None,
                 mode: str | None = "train") -> list[dict]:
    """Lines of ``mode`` (lines without a mode count as ``train``) that ended by env step
    ``steps`` (all when None)."""
    out = []
    for line in lines:
        if mode is not None and line.get("mode", "train") != mode:
            continue
        if steps is not None and int(line.get("env_step", 0)) > steps:
            continue
        out.append(dict(line))
    return out


class EpisodeTracker:
    """Rolling (last ``window`` episodes) and cumulative statistics for TensorBoard.

    ``add(line)`` takes :func:`episode_stats` lines; :meth:`scalars` returns (rates in percent,
    scores through :func:`mtd.metrics.scores`)::

        success_rolling/<task>    success_cumulative/<task>    assigned_rolling/<task>
        score/overall_rolling     score/assigned_rolling
        score/overall_cumulative  score/assigned_cumulative
        episode/length            episode/return                (rolling means)
        episodes                                               (total added)

    It is empty (``{}``) until the first episode.
    """

    def __init__(self, task_names: Sequence[str] = TASKS, window: int = 100):
        if window < 1:
            raise ValueError(f"window must be at least 1, got {window}")
        self.task_names = tuple(task_names)
        self.window = window
        self._recent: collections.deque = collections.deque(maxlen=window)
        self._all: list[dict] = []
        self._cache: tuple[int, dict[str, float]] | None = None

    @classmethod
    def from_file(cls, path: str | os.PathLike, mode: str, task_names: Sequence[str] = TASKS,
                  window: int = 100) -> "EpisodeTracker":
        """A tracker holding the ``mode`` lines already in a stats file (none when it does not
        exist): a resumed run's curves go on from its stored episodes."""
        tracker = cls(task_names, window)
        for line in filter_stats(read_stats(path, task_names), mode=mode):
            tracker.add(line)
        return tracker

    def add(self, line: Mapping[str, Any]) -> None:
        (summary,) = summaries_from_stats([line], self.task_names)
        self._recent.append(summary)
        self._all.append({k: summary[k] for k in ("completed", "assigned",
                                                  "completed_while_assigned")})

    def __len__(self) -> int:
        return len(self._all)

    def scalars(self) -> dict[str, float]:
        """The scalars (recomputed only after :meth:`add`; the cumulative part costs O(n))."""
        if not self._all:
            return {}
        if self._cache is not None and self._cache[0] == len(self._all):
            return dict(self._cache[1])
        rolling = metrics.scores(self._recent)
        total = metrics.scores(self._all)
        out: dict[str, float] = {}
        for j, name in enumerate(self.task_names):
            out[f"success_rolling/{name}"] = float(rolling["overall_rates"][j])
            out[f"success_cumulative/{name}"] = float(total["overall_rates"][j])
            out[f"assigned_rolling/{name}"] = float(rolling["assigned_rates"][j])
        out["score/overall_rolling"] = rolling["overall_score"]
        out["score/assigned_rolling"] = rolling["assigned_score"]
        out["score/overall_cumulative"] = total["overall_score"]
        out["score/assigned_cumulative"] = total["assigned_score"]
        out["episode/length"] = float(np.mean([s["length"] for s in self._recent]))
        out["episode/return"] = float(np.mean([s["reward"] for s in self._recent]))
        out["episodes"] = float(len(self._all))
        self._cache = (len(self._all), out)
        return dict(out)


# -- run.json and summary.json -----------------------------------------------------------------

def tb_writer(path: str | os.PathLike, continues_from: int):
    """A TensorBoard ``SummaryWriter`` on ``path`` for a process that logs from step
    ``continues_from`` on (0 for a fresh run; a restored learner's checkpoint, a resume's env
    steps): what a process before it logged after that step is purged from TensorBoard's view
    (its marker, a session start at ``continues_from + 1``), instead of both histories being
    drawn over the same steps. Every writer marks, a fresh one too: TensorBoard's Python
    loader (``--load_fast=false``) ignores the first marker of a folder, and a learner that
    died before its first checkpoint restarts from 0."""
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(path), purge_step=int(continues_from) + 1)


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    """Writes JSON to a temp file in the same directory, fsyncs it and renames it over ``path``
    (readers see the old or the new file, never a torn one)."""
    text = json.dumps(_finite(obj), indent=2, default=_json_default, allow_nan=False) + "\n"
    atomic_write_bytes(path, text.encode())


def _finite(obj):
    """NaN and infinities become None (strict JSON); numpy values become Python ones."""
    if isinstance(obj, Mapping):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _finite(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _read_json(path: Path) -> dict | None:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    try:  # (bad UTF-8 raised UnicodeDecodeError naming no file, past every caller's check)
        obj = json.loads(data.decode("utf-8"))
    except ValueError as exc:
        raise RunDirError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise RunDirError(f"{path}: must hold a JSON object")
    return obj


def _config_dict(config) -> dict:
    if config is None or isinstance(config, Mapping):
        return dict(config or {})
    from mtd.config import config_to_dict  # a Config dataclass

    return config_to_dict(config)


def make_run_info(strategy: str, seed: int, config, config_name: str, steps: int,
                  task_names: Sequence[str] = TASKS, **extra) -> dict:
    """A ``run.json`` dict; ``config`` is a :class:`mtd.config.Config` or its dict."""
    info = {"format": FORMAT_VERSION, "strategy": str(strategy), "seed": int(seed),
            "config": _config_dict(config), "config_name": str(config_name),
            "steps": int(steps), "task_names": list(task_names),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    info.update(extra)
    return info


def write_run_info(run_dir: str | os.PathLike, info: Mapping[str, Any]) -> None:
    """Writes ``run.json`` atomically (creating the directory); requires :data:`RUN_INFO_KEYS`."""
    missing = [key for key in RUN_INFO_KEYS if key not in info]
    if missing:
        raise ValueError(f"run info lacks key(s) {missing}; required: {list(RUN_INFO_KEYS)}")
    info = dict(info)
    info["config"] = _config_dict(info["config"])
    info.setdefault("format", FORMAT_VERSION)
    atomic_write_json(Path(run_dir) / RUN_INFO, info)


def read_run_info(run_dir: str | os.PathLike, strategy: bool = False) -> dict:
    """``run.json`` of a run directory; :class:`RunDirError` when there is none or its values
    are of the wrong kinds or out of range, and with ``strategy`` (a resume, a sweep: they
    train with it) when its strategy does not parse. A report reads runs whose strategies an
    older version accepted (' ' until the twenty-first session) without the last check."""
    info = _read_json(Path(run_dir) / RUN_INFO)
    if info is None:
        raise RunDirError(f"{run_dir} is not a run directory (no {RUN_INFO})")
    missing = [key for key in RUN_INFO_KEYS if key not in info]
    if missing:
        raise RunDirError(f"{Path(run_dir) / RUN_INFO} lacks key(s) {missing}")
    problem = _run_info_problem(info, strategy)
    if problem:  # a string seed, a list config: they raised deep in a resume, sweep or report
        raise RunDirError(f"{Path(run_dir) / RUN_INFO}'s {problem}")
    return info


_RUN_INFO_TYPES = {"strategy": str, "config_name": str, "seed": int, "steps": int,
                   "config": dict, "task_names": list}
_KIND_NAMES = {str: "a string", int: "an integer", dict: "a mapping", list: "a list"}


def _run_info_problem(info: Mapping, strategy: bool) -> str | None:
    """What is wrong with a parsed run.json's values (None when nothing): the kinds of its
    keys, the seed's and budget's ranges, and with ``strategy`` one that does not parse."""
    import warnings

    from mtd.replay import training_strategy

    for key, kind in _RUN_INFO_TYPES.items():
        value = info[key]
        if isinstance(value, bool) or not isinstance(value, kind):
            return f"{key} is {value!r}, not {_KIND_NAMES[kind]}"
    if not all(isinstance(name, str) for name in info["task_names"]):
        return f"task_names is {info['task_names']!r}, not a list of task names"
    if not 0 <= info["seed"] < 2**32 or info["steps"] <= 0:
        return f"seed {info['seed']} or steps {info['steps']} is out of range"
    if not strategy:
        return None
    try:
        with warnings.catch_warnings():  # a set without PaFc: warned when it was launched
            warnings.simplefilter("ignore")
            training_strategy(info["strategy"])
    except ValueError as exc:
        return f"strategy {info['strategy']!r} is not one: {' '.join(str(exc).split())}"
    return None


def is_run_dir(path: str | os.PathLike) -> bool:
    return (Path(path) / RUN_INFO).is_file()


def file_in_the_way(path: str | os.PathLike) -> Path | None:
    """The file (not a directory) at ``path`` or at a folder above it, which would keep a run
    directory from being made there; None when there is none."""
    path = Path(path)
    return next((d for d in (path, *path.parents) if d.exists() and not d.is_dir()), None)


def _score_block(lines: list[dict], task_names: Sequence[str]) -> dict:
    if not lines:
        return {"episodes": 0, "overall_score": None, "assigned_score": None,
                "overall_rates": {}, "assigned_rates": {}}
    result = metrics.scores(summaries_from_stats(lines, task_names))
    return {
        "episodes": result["episodes"],
        "overall_score": result["overall_score"],
        "assigned_score": result["assigned_score"],
        "overall_rates": dict(zip(task_names, map(float, result["overall_rates"]))),
        "assigned_rates": dict(zip(task_names, map(float, result["assigned_rates"]))),
    }


def write_summary(run_dir: str | os.PathLike, *, strategy: str, seed: int, config,
                  env_steps: int, updates: int, train_ratio_achieved: float | None,
                  train_ratio_target: float | None = None, finished: bool,
                  wall_time_s: float, task_names: Sequence[str] | None = None,
                  steps: int | None = None, **extra) -> dict:
    """Scores the run's training episodes (``stats.jsonl``, cut at env step ``steps`` when
    given) with :mod:`mtd.metrics` and writes ``summary.json`` atomically; returns the dict.

    ``config`` is a Config or its dict; ``train_ratio_target`` defaults to
    ``1 / config.run.train_every``; ``task_names`` defaults to run.json's, else :data:`TASKS`.
    Rates are percent per task name; scores are None while there are no episodes. When
    ``eval.jsonl`` has episodes the summary also has ``eval`` with the same score fields.
    ``extra`` keys (fps, policy lag, ...) are stored as given.
    """
    run_dir = Path(run_dir)
    cfg = _config_dict(config)
    if task_names is None:
        info = _read_json(run_dir / RUN_INFO) or {}
        task_names = info.get("task_names", TASKS)
    task_names = list(task_names)
    if train_ratio_target is None:
        train_every = cfg.get("run", {}).get("train_every")
        train_ratio_target = 1.0 / train_every if train_every else None
    train = filter_stats(read_stats(run_dir / STATS, task_names), steps, mode="train")
    summary = {
        "format": FORMAT_VERSION, "strategy": str(strategy), "seed": int(seed), "config": cfg,
        "env_steps": int(env_steps), "updates": int(updates),
        "train_ratio_achieved": train_ratio_achieved, "train_ratio_target": train_ratio_target,
        **_score_block(train, task_names),
        "finished": bool(finished), "wall_time_s": float(wall_time_s),
        "task_names": task_names, "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    evals = filter_stats(read_stats(run_dir / EVAL_STATS, task_names), steps, mode=None)
    if evals:
        summary["eval"] = _score_block(evals, task_names)
    summary.update(extra)
    atomic_write_json(run_dir / SUMMARY, summary)
    return _finite(summary)


def read_summary(run_dir: str | os.PathLike) -> dict | None:
    """``summary.json`` of a run directory, or None while the run has not written one;
    :class:`RunDirError` when a value the report and the sweep read is of the wrong kind (a
    hand-edited ``env_steps: "12"`` was a format error deep in the report)."""
    path = Path(run_dir) / SUMMARY
    summary = _read_json(path)
    for key, kinds, what in (("env_steps", (int,), "an integer"),
                             ("finished", (bool,), "true or false"),
                             ("stopped_by_signal", (bool,), "true or false"),
                             ("overall_score", (int, float, type(None)), "a number or null"),
                             ("assigned_score", (int, float, type(None)), "a number or null"),
                             ("error", (str, type(None)), "a string or null")):
        if summary is None or key not in summary:
            continue
        value = summary[key]
        if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
            raise RunDirError(f"{path}'s {key} is {value!r}, not {what}")
        if key == "env_steps" and value < 0:
            raise RunDirError(f"{path}'s env_steps is {value}, not a count (>= 0)")
    return summary
