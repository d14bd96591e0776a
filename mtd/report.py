"""``python -m mtd.report RUN_DIR... --out DIR``: the paper's tables and plots for our runs.

Runs are grouped by the strategy in their ``run.json``. Each run is scored from its training
episodes (``stats.jsonl``, optionally only those that ended by ``--steps``) with
:mod:`mtd.metrics`; a strategy's numbers are the mean over its seeds, with the sample standard
deviation over seeds (n - 1 in the denominator) beside the scores. The report works on runs
that are still going (no ``summary.json`` yet) and says how many env steps each one covers.

``DIR`` receives ``report.md`` (runs table, per-task success in the layout of the paper's
Appendix A, Overall and Assigned scores as in Figure 4 and Table 2, greedy evaluation episodes
in a separate section when there are any), ``report.json`` (the same numbers), and PNG plots:
``scores.png``, ``per_task.png``, one ``curve-<run>.png`` per run (Figure 3) and, with
evaluation episodes, ``eval_scores.png``. A RUN_DIR may
also be a folder whose subfolders are run directories (a sweep's ``--logdir``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from mtd import metrics, runlog
from mtd.atomic import atomic_write_bytes
from mtd.cli import OneLineParser

__all__ = ["PAPER_ORDER", "PAPER_NAMES", "RunData", "canonical_strategy", "load_run", "expand_paths", "aggregate",
           "build_report", "write_report", "main"]

# Column order of the paper's Appendix A table, and the paper's names.
PAPER_ORDER = ("nr", "aa", "cpa", "fc", "ac", "all")
PAPER_NAMES = {"nr": "No Relabel", "aa": "All Assigned", "cpa": "Completed or Past Assigned",
               "fc": "Future Completed", "ac": "All Assigned or Completed", "all": "All Tasks"}


@dataclasses.dataclass
class RunData:
    """One run directory, scored over its training episodes up to ``steps``."""

    path: Path
    info: dict
    summary: dict | None
    train: list[dict]  # stats lines counted (mode train, env_step <= steps)
    evals: list[dict]  # eval.jsonl lines counted
    result: dict | None  # metrics.scores over train (None without episodes)
    eval_result: dict | None
    covered: int  # env step of the last counted training episode
    progress: int = 0  # env steps the run took: summary.json's, else state.json's, else the
    #                    last training episode's (any, counted or not)
    label: str = ""
    failure: str = ""  # why the run failed, when its launcher (mtd.sweep) knows

    @property
    def strategy(self) -> str:
        return canonical_strategy(str(self.info["strategy"]))

    @property
    def seed(self) -> int:
        return int(self.info["seed"])

    @property
    def last_write_age_s(self) -> float:
        """Seconds since anything in the run directory's top level was last written. A live
        run's atomic writes make and rename temporary files meanwhile: an entry gone between
        the listing and its ``stat`` is skipped."""
        times = []
        for p in self.path.iterdir():
            try:
                times.append(p.stat().st_mtime)
            except FileNotFoundError:
                continue
        return max(0.0, time.time() - max(times, default=0.0))

    @property
    def status(self) -> str:
        error = self.failure or (self.summary or {}).get("error")
        if error:
            return f"failed: {' '.join(str(error).split())[:120]}"
        if self.summary is None:
            return "running"
        return "finished" if self.summary.get("finished") else "stopped"


def load_run(path: str | Path, steps: int | None = None) -> RunData:
    """A run scored over its episodes that ended by env step ``steps`` and by its own budget
    (``run.json``'s ``steps``), as its ``summary.json`` is. The runtime stamps no line past
    the budget (its last grant may pass it by fewer steps than an actor's env count: episodes
    ending in those steps are stamped with the budget and count); lines past it, from runs of
    before the twenty-second session or other tools, do not count."""
    path = Path(path)
    info = runlog.read_run_info(path)
    names = list(info["task_names"])
    budget = int(info.get("steps") or 0)
    if budget > 0:
        steps = budget if steps is None else min(steps, budget)
    lines = runlog.read_stats(path / runlog.STATS, names)  # (unknown task: file and line)
    train = runlog.filter_stats(lines, steps, mode="train")
    evals = runlog.filter_stats(runlog.read_stats(path / runlog.EVAL_STATS, names), steps,
                                mode=None)

    def score(lines):
        return metrics.scores(runlog.summaries_from_stats(lines, names)) if lines else None

    covered = max((int(line.get("env_step", 0)) for line in train), default=0)
    summary = runlog.read_summary(path)
    progress = max((int(line.get("env_step", 0)) for line in lines
                    if line.get("mode", "train") == "train"), default=0)
    if summary is not None and "env_steps" in summary:
        progress = int(summary["env_steps"])
    else:
        state = runlog._read_json(path / runlog.STATE)
        if isinstance(state, dict) and isinstance(state.get("env_steps"), int):
            progress = max(progress, state["env_steps"])
    return RunData(path, info, summary, train, evals, score(train), score(evals), covered,
                   progress)


def expand_paths(paths: Sequence[str | Path], skipped: list | None = None) -> list[Path]:
    """Run directories named by ``paths``: each is a run directory or a folder of them.

    A path that does not exist is an error (a typo). One that exists but is neither (a stray
    file or folder that ``runs/*`` picks up) is an error when it is all that was given, else
    it is appended to ``skipped`` as ``(path, why)`` (when given; :func:`main` prints them)
    and left out; so is a sub-folder of a folder of runs that holds runs itself (it is not
    read: one level only)."""
    out: list[Path] = []
    strays: list[Path] = []
    nested: list[Path] = []
    for p in map(Path, paths):
        if runlog.is_run_dir(p):
            out.append(p)
            continue
        if not p.exists():
            raise runlog.RunDirError(f"{p} does not exist (give run directories or folders "
                                     "of them)")
        subs = sorted(p.iterdir()) if p.is_dir() else []
        children = [c for c in subs if runlog.is_run_dir(c)]
        if not children:
            strays.append(p)
        out.extend(children)
        if children:  # a folder of runs beside runs (runs/sweep/ in runs/): named, not taken
            nested.extend(c for c in subs if _holds_runs(c))
    given = {p.resolve() for p in map(Path, paths)}
    nested = [c for c in nested if c.resolve() not in given]  # passed too: read, not skipped
    if strays and (not out or skipped is None):
        deeper = [c for c in (sorted(strays[0].iterdir()) if strays[0].is_dir() else [])
                  if _holds_runs(c)]
        hint = f" (its sub-folder {deeper[0]} does: pass that)" if deeper else ""
        raise runlog.RunDirError(f"{strays[0]} is not a run directory (no {runlog.RUN_INFO}) "
                                 f"and holds none{hint}")
    if skipped is not None:
        skipped.extend((p, f"not a run directory (no {runlog.RUN_INFO}) and holds none")
                       for p in strays)
        skipped.extend((c, "holds run directories one level down, which are not read: pass "
                           "it too, to report them") for c in nested)
    seen, unique = set(), []
    for p in out:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(p)
    return unique


def _holds_runs(folder: Path) -> bool:
    """A folder, not a run directory itself, with run directories in it."""
    return (folder.is_dir() and not runlog.is_run_dir(folder)
            and any(runlog.is_run_dir(c) for c in folder.iterdir()))


def canonical_strategy(spec: str) -> str:
    """The Table 1 name of a strategy spec (``"CPA"`` and ``"NaFc+FaFc+PaNc+PaFc"`` are both
    ``cpa``), else its canonical ``+`` spec; the spec itself when :mod:`mtd.replay` cannot
    read it."""
    try:
        import warnings

        from mtd.replay.taxonomy import parse_strategy, strategy_name

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return strategy_name(parse_strategy(spec))
    except (ImportError, ValueError):
        return spec.strip()


def _strategy_key(name: str):
    return (PAPER_ORDER.index(name), "") if name in PAPER_ORDER else (len(PAPER_ORDER), name)


def _mean_std(values: Sequence[float]) -> tuple[float, float | None]:
    arr = np.asarray(values, np.float64)
    return float(arr.mean()), (float(arr.std(ddof=1)) if arr.size > 1 else None)


def aggregate(runs: Sequence[RunData], which: str = "result") -> dict[str, dict]:
    """Per strategy over its runs with episodes: mean over seeds of the per-run rates
    (percent), mean and sample std of the per-run scores, and the Crafter score of the mean
    rates (how the paper's Appendix A table relates to its Figure 4)."""
    groups: dict[str, list[RunData]] = {}
    for run in runs:
        if getattr(run, which) is not None:
            groups.setdefault(run.strategy, []).append(run)
    out = {}
    for name in sorted(groups, key=_strategy_key):
        results = [getattr(r, which) for r in groups[name]]
        overall = np.mean([r["overall_rates"] for r in results], 0)
        assigned = np.mean([r["assigned_rates"] for r in results], 0)
        o_mean, o_std = _mean_std([r["overall_score"] for r in results])
        a_mean, a_std = _mean_std([r["assigned_score"] for r in results])
        out[name] = {
            "runs": len(results), "seeds": sorted(r.seed for r in groups[name]),
            "episodes": int(sum(r["episodes"] for r in results)),
            "overall_rates": overall.tolist(), "assigned_rates": assigned.tolist(),
            "overall_score_mean": o_mean, "overall_score_std": o_std,
            "assigned_score_mean": a_mean, "assigned_score_std": a_std,
            "overall_scores": [r["overall_score"] for r in results],
            "assigned_scores": [r["assigned_score"] for r in results],
            "score_of_mean_overall_rates": metrics.crafter_score(overall),
            "score_of_mean_assigned_rates": metrics.crafter_score(assigned),
        }
    return out


# -- Markdown ----------------------------------------------------------------------------------

def _pm(mean: float, std: float | None) -> str:
    return f"{mean:.2f} ± {std:.2f}" if std is not None else f"{mean:.2f} (one seed)"


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]], align: str = "") -> list[str]:
    align = align or "l" + "r" * (len(header) - 1)
    sep = ["---:" if a == "r" else "---" for a in align]
    lines = ["| " + " | ".join(map(str, header)) + " |", "| " + " | ".join(sep) + " |"]
    lines += ["| " + " | ".join(map(str, row)) + " |" for row in rows]
    return lines


STALE_S = 900  # a run without summary.json and without a write for this long is suspect


def _age(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def _runs_section(runs: Sequence[RunData], steps: int | None,
                  warnings: Sequence[str]) -> list[str]:
    rows = []
    for r in runs:
        budget = int(r.info.get("steps", 0))
        run_steps = r.summary.get("env_steps") if r.summary else None
        note = ""
        want = _scored_budget(r, steps)
        if _short(r, steps):
            note = f" ({100.0 * r.progress / max(want, 1):.0f} % of {want:,})"
        status = r.status
        if status == "running":
            age = r.last_write_age_s
            status = (f"running (last write {_age(age)} ago)" if age < STALE_S else
                      f"no summary, last write {_age(age)} ago: crashed or stalled?")
        rows.append([r.strategy, r.seed, f"`{r.label}`", r.info.get("config_name", ""),
                     f"{budget:,}", f"{r.covered:,}{note}",
                     f"{run_steps:,}" if run_steps is not None else "—",
                     len(r.train), status])
    out = ["## Runs", "",
           "*env steps covered*: the run's aggregate env step when the last counted training "
           "episode ended" + (f" (episodes ending after step {steps:,} are not counted)"
                              if steps else "") +
           ". *env steps (run)*: from `summary.json`; — while the run has not written one. "
           "*status*: finished, stopped (summary written, budget not reached; `--resume` "
           "continues it), failed (the run's error, from `summary.json` or the sweep that "
           "launched it; its episodes so far are counted) or running (no `summary.json` yet; "
           f"flagged when nothing in the run directory changed for {STALE_S // 60} min).", ""]
    out += _table(["strategy", "seed", "run", "config", "budget", "env steps covered",
                   "env steps (run)", "episodes", "status"], rows, "lrllrrrrl")
    empty = [r.label for r in runs if r.result is None]
    if empty:
        out += ["", f"Runs without training episodes yet (left out of the tables): "
                    f"{', '.join(empty)}."]
    out += [line for warning in warnings for line in ("", f"**Warning**: {warning}")]
    return out


def comparability_warnings(runs: Sequence[RunData], steps: int | None) -> list[str]:
    """Why the scores tables may compare unlike runs: within a strategy (configs, budgets,
    repeated seeds), between strategies (the table ranks them: until the twenty-fourth session
    a 200k-step nr beside a 1M-step cpa of another train_every passed without a word), and
    runs scored as full seeds that covered only part of their budget (a run that failed
    early)."""
    out = []
    # the configs themselves, not their names: two `paper` runs with other --set values are
    # unlike, `paper` and `configs/paper.yaml` alike (until the twenty-second session the
    # names were compared, which missed the one and flagged the other)
    configs: dict[str, list[dict]] = {}
    for r in runs:
        configs.setdefault(r.strategy, []).append(_flat_config(r.info.get("config")))
    differing = {s: _differing_keys(c) for s, c in configs.items()}
    mixed = [f"{s} ({_some(keys)})" for s, keys in differing.items() if keys]
    if mixed:
        out.append(f"strategies {'; '.join(mixed)} mix runs of different configs (the keys "
                   "named differ between their runs); their means compare unlike runs.")
    across = [k for k in _differing_keys([c for cs in configs.values() for c in cs])
              if not any(k in keys for keys in differing.values())]
    if len(configs) > 1 and across:
        out.append(f"the strategies were run with different configs ({_some(across)} differ "
                   "between strategies): the tables rank unlike runs.")
    budgets, seeds = {}, {}
    for r in runs:  # the budget each run is scored over: its own, or --steps below it
        budgets.setdefault(r.strategy, set()).add(_scored_budget(r, steps))
        seeds.setdefault(r.strategy, []).append(r.seed)
    mixed = [s for s, b in budgets.items() if len(b) > 1]
    if mixed:
        out.append(f"strategies {', '.join(mixed)} mix runs of different budgets (e.g. the "
                   "paper's 200k and 1M stages); their means average unlike runs: report "
                   "each stage on its own, or pass `--steps`.")
    elif len({b for bs in budgets.values() for b in bs}) > 1:
        each = ", ".join(f"{s} {next(iter(b)):,}" for s, b in budgets.items())
        out.append(f"the strategies are scored over different budgets ({each} env steps): "
                   "the tables rank unlike runs; pass `--steps` at the smallest.")
    unrecorded = _unrecorded_keys([c for cs in configs.values() for c in cs])
    if unrecorded:
        out.append(f"some runs' run.json does not record {_some(unrecorded)} (runs of older "
                   "code, whose default may have differed): the configs cannot be compared "
                   "there.")
    repeated = [s for s, n in seeds.items() if len(n) > len(set(n))]
    if repeated:
        out.append(f"strategies {', '.join(repeated)} hold several runs of one seed; they count "
                   "as separate seeds in the means and deviations.")
    partial = [f"`{r.label}` ({100.0 * r.progress / max(_scored_budget(r, steps), 1):.0f} % "
               f"of {_scored_budget(r, steps):,})" for r in runs
               if r.result is not None and _short(r, steps)]
    if partial:
        out.append(f"runs {', '.join(partial)} have not covered the budget they are scored "
                   "over (stopped, failed or still running), yet count as full seeds in the "
                   "means: continue them (`--resume`), pass `--steps` at their coverage, or "
                   "leave them out.")
    return out


def _some(keys: Sequence[str]) -> str:
    return ", ".join(keys[:4]) + (", ..." if len(keys) > 4 else "")


def _short(r: RunData, steps: int | None) -> bool:
    """Whether the run has not (yet) taken the env steps it is scored over: a run stopped at
    3,000 steps and reported at ``--steps 1500`` is not, though its last counted episode
    ended before step 1,500."""
    return r.status != "finished" and r.progress < _scored_budget(r, steps)


def _scored_budget(r: RunData, steps: int | None) -> int:
    budget = int(r.info.get("steps", 0))
    return min(budget, steps) if steps else budget


def _flat_config(config) -> dict:
    """``{"section.key": value}`` of a run.json config (``{}`` for a run without one)."""
    if not isinstance(config, dict):
        return {}
    return {f"{section}.{key}": value for section, keys in config.items()
            if isinstance(keys, dict) for key, value in keys.items()}


# keys that change how a run executes, not what it learns: a resume with --set run.device=cpu
# or other learner threads writes them into run.json, and that is no unlike run
EXECUTION_KEYS = frozenset({"run.device", "run.learner_threads", "run.learner_cpus",
                            "run.log_every", "run.checkpoint_every", "run.compile",
                            "run.shard_resource"})


def _differing_keys(configs: Sequence[dict]) -> list[str]:
    """The keys whose values are not the same in all of ``configs`` that record them, sorted
    (leaving out :data:`EXECUTION_KEYS`). A key some configs lack (runs of older code) is
    :func:`_unrecorded_keys`', not a difference."""
    keys = (set().union(*configs) if configs else set()) - EXECUTION_KEYS
    return sorted(k for k in keys if len({json.dumps(c[k], sort_keys=True)
                                          for c in configs if k in c}) > 1)


def _unrecorded_keys(configs: Sequence[dict]) -> list[str]:
    """The keys some of ``configs`` record and others do not (their runs' code predates the
    key, whose default may have been another: ``replay.prioritize_ends`` was off before the
    thirteenth session), sorted, leaving out :data:`EXECUTION_KEYS`; configs that record
    nothing (no ``config`` in ``run.json``) do not count."""
    configs = [c for c in configs if c]
    keys = (set().union(*configs) if configs else set()) - EXECUTION_KEYS
    return sorted(k for k in keys if not all(k in c for c in configs))


def _scores_section(agg: dict, title: str, what: str) -> list[str]:
    order = sorted(agg, key=lambda s: -agg[s]["overall_score_mean"])
    rows = [[f"`{s}`", PAPER_NAMES.get(s, "custom"), agg[s]["runs"], agg[s]["episodes"],
             _pm(agg[s]["overall_score_mean"], agg[s]["overall_score_std"]),
             _pm(agg[s]["assigned_score_mean"], agg[s]["assigned_score_std"]),
             f"{agg[s]['score_of_mean_overall_rates']:.2f}"] for s in order]
    return [title, "",
            f"Crafter scores (percent scale, `mtd.metrics`) over {what}: mean ± sample standard "
            "deviation over seeds, sorted by Overall score as in the paper's Figure 4 "
            "(Table 2 reports the same two scores at 1M steps). *Overall*: success of every "
            "task in every episode. *Assigned*: per task, success while assigned among the "
            "episodes it was assigned in. The last column is the Crafter score of the "
            "seed-mean per-task rates, the way the paper's Appendix A table relates to its "
            "Figure 4.", ""] + _table(
        ["strategy", "name", "seeds", "episodes", "Overall score", "Assigned score",
         "score of mean rates"], rows, "llrrrrr")


def _per_task_section(agg: dict, task_names: Sequence[str], key: str, title: str,
                      what: str) -> list[str]:
    cols = list(agg)
    rows = [[name.replace("_", " ")] + [f"{agg[s][key][j] / 100:.4f}" for s in cols]
            for j, name in enumerate(task_names)]
    header = ["Achievements"] + [f"{PAPER_NAMES.get(s, s)} (`{s}`)" for s in cols]
    return [title, "", f"{what} Fractions of episodes (0-1, like the paper's Appendix A; "
                       "multiply by 100 for percent), mean over seeds.", ""] + _table(
        header, rows)


def build_markdown(runs: Sequence[RunData], agg: dict, eval_agg: dict, task_names,
                   steps: int | None, plots: dict, warnings: Sequence[str] = ()) -> str:
    out = ["# MT-Dreamer strategy report", "",
           f"{len(runs)} run(s), {len({r.strategy for r in runs})} strategies; scores from "
           "training episodes" + (f" that ended by env step {steps:,}" if steps else "") +
           ", through `mtd.metrics`.", ""]
    out += _runs_section(runs, steps, warnings) + [""]
    if agg:
        out += _scores_section(agg, "## Overall and Assigned scores (Figure 4, Table 2)",
                               "training episodes") + [""]
        if "scores" in plots:
            out += [f"![Scores per strategy]({plots['scores']})", ""]
        out += _per_task_section(agg, task_names, "overall_rates",
                                 "## Per-task success (Appendix A)",
                                 "Share of training episodes in which the task was completed "
                                 "at least once.") + [""]
        if "per_task" in plots:
            out += [f"![Per-task success per strategy]({plots['per_task']})", ""]
        out += _per_task_section(agg, task_names, "assigned_rates",
                                 "## Per-task success while assigned",
                                 "Per task, the share of the training episodes it was assigned "
                                 "in where it was completed while assigned (the rates behind "
                                 "the Assigned score).") + [""]
    else:
        out += ["No run has training episodes yet: no scores to report.", ""]
    if plots.get("curves"):
        out += ["## Per-task success over training (Figure 3)", "",
                "Rolling success rate (percent of the last episodes) against the run's env "
                "steps; tasks never completed in the run are omitted.", ""]
        out += [f"![{label}]({png})" for label, png in plots["curves"].items()] + [""]
    if eval_agg:
        out += _scores_section(eval_agg, "## Greedy evaluation episodes (not training "
                                         "episodes)", "the greedy-policy evaluation episodes "
                                                      "of `eval.jsonl`; these are *not* the "
                                                      "paper's protocol, which scores training "
                                                      "episodes") + [""]
        if "eval_scores" in plots:
            out += [f"![Greedy evaluation scores per strategy]({plots['eval_scores']})", ""]
        out += _per_task_section(eval_agg, task_names, "overall_rates",
                                 "### Per-task success of the evaluation episodes",
                                 "Evaluation episodes only.") + [""]
    return "\n".join(out)


# -- plots -------------------------------------------------------------------------------------

def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)  # Agg canvas without touching pyplot's global backend
    return fig


def _save(fig, path: Path) -> None:
    """Renders ``fig`` as PNG into memory and writes it atomically: a report stopped mid-write
    (``ray job stop``'s SIGKILL, a full disk) leaves the old plot or none, never half of one."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    atomic_write_bytes(path, buf.getvalue())


def plot_scores(agg: dict, path: Path, title: str = "Crafter scores per strategy") -> None:
    order = sorted(agg, key=lambda s: -agg[s]["overall_score_mean"])
    x = np.arange(len(order))
    fig = _figure(max(5.0, 1.2 * len(order) + 2), 4.0)
    ax = fig.add_subplot()
    for offset, kind, color in ((-0.2, "overall", "tab:blue"), (0.2, "assigned", "tab:orange")):
        means = [agg[s][f"{kind}_score_mean"] for s in order]
        stds = [agg[s][f"{kind}_score_std"] or 0.0 for s in order]
        ax.bar(x + offset, means, 0.4, yerr=stds, capsize=4, color=color,
               label=f"{kind.capitalize()} score")
        for i, s in enumerate(order):
            vals = agg[s][f"{kind}_scores"]
            ax.plot([x[i] + offset] * len(vals), vals, "k.", markersize=4)
    ax.set_xticks(x, [s for s in order])
    ax.set_ylabel("Crafter score (%)")
    ax.set_title(f"{title} (mean ± std over seeds, dots: seeds)")
    ax.legend()
    fig.tight_layout()
    _save(fig, path)


def plot_per_task(agg: dict, task_names: Sequence[str], path: Path) -> None:
    cols = list(agg)
    k = len(task_names)
    width = 0.8 / max(len(cols), 1)
    fig = _figure(max(8.0, 0.6 * k + 2), 4.5)
    ax = fig.add_subplot()
    for i, s in enumerate(cols):
        ax.bar(np.arange(k) - 0.4 + width * (i + 0.5), agg[s]["overall_rates"], width, label=s)
    ax.set_yscale("symlog", linthresh=0.1)
    ax.set_ylim(0, 100)
    ax.set_xticks(np.arange(k), [n.replace("_", " ") for n in task_names], rotation=60,
                  ha="right")
    ax.set_ylabel("success rate (%, symlog)")
    ax.set_title("Per-task success per strategy (mean over seeds)")
    ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.subplots_adjust(left=0.07, right=0.9, top=0.92, bottom=0.3)
    _save(fig, path)


def rolling_success(run: RunData, window: int) -> tuple[np.ndarray, np.ndarray]:
    """(env steps, rates) of a run's training episodes in env-step order: rates[i, j] is the
    percent of the last ``window`` episodes up to episode i that completed task j."""
    lines = sorted(run.train, key=lambda line: int(line.get("env_step", 0)))
    summaries = runlog.summaries_from_stats(lines, run.info["task_names"])
    done = np.stack([s["completed"] for s in summaries]).astype(np.float64)
    csum = np.concatenate([np.zeros((1, done.shape[1])), np.cumsum(done, 0)])
    idx = np.arange(1, len(done) + 1)
    lo = np.maximum(idx - window, 0)
    rates = 100.0 * (csum[idx] - csum[lo]) / (idx - lo)[:, None]
    steps = np.asarray([int(line.get("env_step", 0)) for line in lines])
    return steps, rates


def plot_curve(run: RunData, path: Path, window: int) -> list[str]:
    """Figure 3 for one run; returns the tasks drawn (those completed at least once)."""
    steps, rates = rolling_success(run, window)
    names = list(run.info["task_names"])
    ever = rates.max(0) > 0
    fig = _figure(8.0, 4.5)
    ax = fig.add_subplot()
    import matplotlib

    colors = matplotlib.colormaps["tab20"]
    for n, j in enumerate(np.flatnonzero(ever)):
        ax.plot(steps, rates[:, j], label=names[j].replace("_", " "), linewidth=1.2,
                color=colors(n % 20), linestyle="-" if n < 20 else "--")
    ax.set_xlabel("env steps")
    ax.set_ylabel(f"success rate (%, last {window} episodes)")
    ax.set_ylim(0, 100)
    ax.set_title(f"{run.strategy} seed {run.seed}: per-task success over training")
    if ever.any():
        ax.legend(fontsize="x-small", ncol=2, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.subplots_adjust(left=0.08, right=0.62, top=0.92, bottom=0.11)
    _save(fig, path)
    return [names[j] for j in np.flatnonzero(ever)]


# -- driver ------------------------------------------------------------------------------------

def _labels(runs: Sequence[RunData]) -> None:
    """A label per run, unique (its curve's file name): the folder's name, else strategy and
    seed, numbered while taken (``a/cpa-seed0``, ``b/cpa-seed0`` and ``c/cpa-seed0-2`` gave two
    runs one label and one curve overwrote the other until the twenty-fourth session)."""
    names = [r.path.resolve().name for r in runs]  # (the name of "." is "")
    taken: set[str] = set()
    for r, name in zip(runs, names):
        base = name if names.count(name) == 1 else f"{r.strategy}-seed{r.seed}"
        label, n = base, 1
        while label in taken or (label != name and label in names):
            n += 1
            label = f"{base}-{n}"
        r.label = label
        taken.add(label)


def build_report(paths: Sequence[str | Path], steps: int | None = None,
                 failed: Mapping[str | Path, str] | None = None,
                 skipped: list | None = None) -> tuple[list, dict, dict]:
    """Loads and scores the runs: (runs, training aggregate, evaluation aggregate).
    ``failed`` maps run directories to why they failed (what :mod:`mtd.sweep` saw);
    ``skipped`` is as :func:`expand_paths`'s."""
    if steps is not None and steps <= 0:
        raise ValueError(f"--steps must be positive, got {steps}")
    runs = [load_run(p, steps) for p in expand_paths(paths, skipped)]
    why = {Path(p).resolve(): str(text) for p, text in (failed or {}).items()}
    for r in runs:
        r.failure = why.get(r.path.resolve(), "")
    for r in runs[1:]:
        if list(r.info["task_names"]) != list(runs[0].info["task_names"]):
            raise runlog.RunDirError(f"the runs have different task sets: "
                                     f"{_task_difference(runs[0], r)}; report them separately")
    runs.sort(key=lambda r: (_strategy_key(r.strategy), r.seed, str(r.path)))
    _labels(runs)
    return runs, aggregate(runs, "result"), aggregate(runs, "eval_result")


def _task_difference(a: RunData, b: RunData) -> str:
    """Where two runs' task lists first differ, naming both runs."""
    ta, tb = list(a.info["task_names"]), list(b.info["task_names"])
    na, nb = repr(str(a.path)), repr(str(b.path))
    if len(ta) != len(tb):
        return f"{na} has {len(ta)} tasks, {nb} has {len(tb)}"
    j = next(i for i, (x, y) in enumerate(zip(ta, tb)) if x != y)
    return f"task {j} is {ta[j]!r} in {na} and {tb[j]!r} in {nb}"


def write_report(paths: Sequence[str | Path], out: str | Path, steps: int | None = None,
                 window: int = 100, curves: str = "all",
                 failed: Mapping[str | Path, str] | None = None,
                 skipped: list | None = None) -> dict:
    """Writes report.md, report.json and the PNGs to ``out``; returns report.json's dict."""
    if curves not in ("all", "first", "none"):
        raise ValueError(f"curves must be all, first or none; got {curves!r}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"the report folder {str(out)!r} is a file: give a folder (made if "
                         "missing)")
    old_plots = _plots_written(out)  # before anything is loaded or written
    runs, agg, eval_agg = build_report(paths, steps, failed, skipped)
    task_names = list(runs[0].info["task_names"])
    out.mkdir(parents=True, exist_ok=True)
    plots: dict[str, Any] = {"curves": {}}
    if agg:
        plot_scores(agg, out / "scores.png")
        plot_per_task(agg, task_names, out / "per_task.png")
        plots.update(scores="scores.png", per_task="per_task.png")
    if eval_agg:
        plot_scores(eval_agg, out / "eval_scores.png", "Greedy evaluation scores")
        plots["eval_scores"] = "eval_scores.png"
    firsts = set()
    for r in runs:
        if r.result is None or curves == "none" or (curves == "first" and r.strategy in firsts):
            continue
        firsts.add(r.strategy)
        png = f"curve-{r.label}.png"
        drawn = plot_curve(r, out / png, window)
        plots["curves"][r.label] = png
        plots.setdefault("curve_tasks", {})[r.label] = drawn
    warnings = comparability_warnings(runs, steps)
    atomic_write_bytes(out / "report.md", build_markdown(runs, agg, eval_agg, task_names, steps,
                                                         plots, warnings).encode())
    data = {
        "steps": steps, "task_names": task_names, "std": "sample (ddof=1) over seeds",
        "rates": "percent",
        "runs": [{"path": str(r.path), "label": r.label, "strategy": r.strategy,
                  "seed": r.seed, "status": r.status, "budget": r.info.get("steps"),
                  "config_name": r.info.get("config_name"), "covered_env_steps": r.covered,
                  "run_env_steps": r.summary.get("env_steps") if r.summary else None,
                  "episodes": len(r.train), "eval_episodes": len(r.evals),
                  "last_write_age_s": r.last_write_age_s,
                  "overall_score": r.result["overall_score"] if r.result else None,
                  "assigned_score": r.result["assigned_score"] if r.result else None}
                 for r in runs],
        "strategies": agg, "eval": eval_agg, "plots": plots,
        "warnings": warnings,
    }
    runlog.atomic_write_json(out / "report.json", data)
    for name in old_plots - _plot_files(plots):  # an earlier report's, not redrawn: stale
        stale = out / name
        try:
            if stale.is_file() or stale.is_symlink():
                stale.unlink()
        except (OSError, ValueError):  # the report is written: a plot left is no error
            pass
    return data


def _plot_files(plots: Mapping) -> set[str]:
    """The file names a report.json's ``plots`` lists."""
    names = {v for v in plots.values() if isinstance(v, str)}
    curves = plots.get("curves")
    if isinstance(curves, Mapping):
        names |= {v for v in curves.values() if isinstance(v, str)}
    return {n for n in names if n == Path(n).name and n.endswith(".png")}


def _plots_written(out: Path) -> set[str]:
    """The plots the report.json already in ``out`` lists (an earlier report's), so that a new
    report there removes those it does not redraw; only files a report wrote are removed."""
    try:
        old = json.loads((out / "report.json").read_text())
        return _plot_files(old.get("plots") or {})
    except (OSError, ValueError, AttributeError):
        return set()


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog="python -m mtd.report", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", metavar="RUN_DIR",
                        help="run directories, or folders whose subfolders are run directories")
    parser.add_argument("--out", required=True, help="folder for report.md, report.json, PNGs")
    parser.add_argument("--steps", type=int, default=None,
                        help="count only training episodes that ended by this env step")
    parser.add_argument("--window", type=int, default=100,
                        help="episodes in the rolling window of the curves (default 100)")
    parser.add_argument("--curves", choices=("all", "first", "none"), default="all",
                        help="Figure 3 curves for every run, the first seed per strategy, "
                             "or none")
    args = parser.parse_args(argv)
    if args.window < 1:
        print(f"error: --window must be at least 1, got {args.window}", file=sys.stderr)
        return 2
    skipped: list[Path] = []
    try:
        data = write_report(args.runs, args.out, args.steps, args.window, args.curves,
                            skipped=skipped)
    except (runlog.RunDirError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for p, why in skipped:
        print(f"warning: skipped {p}: {why}", file=sys.stderr)
    for warning in data["warnings"]:
        print(f"warning: {warning.replace('`', '')}", file=sys.stderr)
    n_runs, n_strategies = len(data["runs"]), len(data["strategies"])
    print(f"report: {Path(args.out) / 'report.md'} ({n_runs} run{'s' * (n_runs != 1)}, "
          f"{n_strategies} {'strategy' if n_strategies == 1 else 'strategies'} with episodes)")
    width = max([8, *map(len, data["strategies"])])
    for name, s in sorted(data["strategies"].items(),
                          key=lambda kv: -kv[1]["overall_score_mean"]):
        overall = _pm(s["overall_score_mean"], s["overall_score_std"])
        print(f"  {name:<{width}} Overall {overall:<18}"
              f" Assigned {_pm(s['assigned_score_mean'], s['assigned_score_std'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
