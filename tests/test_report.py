"""mtd.report on synthetic run directories: numbers, layout, plots, running runs, bad input."""

from __future__ import annotations

import json
import os
import re
import statistics
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mtd import metrics, report, runlog
from mtd.tasks import TASKS
from test_runlog import synthetic_record, write_synthetic_run

ROOT = Path(__file__).resolve().parent.parent
STRATS = ("nr", "cpa", "ac")
SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """3 strategies x 3 seeds; seed 2 of ac still running (no summary.json)."""
    root = tmp_path_factory.mktemp("runs")
    summaries = {}
    for s in STRATS:
        for seed in SEEDS:
            running = s == "ac" and seed == 2
            summaries[s, seed] = write_synthetic_run(
                root / f"{s}-seed{seed}", s, seed, 45, steps=100_000,
                finished=None if running else True, eval_episodes=4 if s == "cpa" else 0)
    return root, summaries


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    assert data[12:16] == b"IHDR" and data[-8:-4] == b"IEND"
    return struct.unpack(">II", data[16:24])


def table_rows(md: str, heading: str) -> list[list[str]]:
    """The body rows of the first Markdown table after ``heading``."""
    part = md.split(heading, 1)[1]
    rows = [line for line in part.splitlines() if line.startswith("|")]
    out = []
    for line in rows[2:]:
        out.append([c.strip() for c in line.strip("|").split("|")])
        if part.split(line, 1)[1].startswith("\n\n") or part.split(line, 1)[1] == "":
            break
    return out


def test_report_numbers_equal_metrics_over_the_same_episodes(sweep, tmp_path):
    root, summaries = sweep
    data = report.write_report([root], tmp_path / "out", curves="first")
    assert [r["strategy"] for r in data["runs"]] == [s for s in STRATS for _ in SEEDS]
    for s in STRATS:
        per_seed = [metrics.scores(summaries[s, seed]) for seed in SEEDS]
        agg = data["strategies"][s]
        overall = [r["overall_score"] for r in per_seed]
        assigned = [r["assigned_score"] for r in per_seed]
        assert agg["overall_scores"] == pytest.approx(overall, rel=1e-12)
        assert agg["overall_score_mean"] == pytest.approx(np.mean(overall), rel=1e-12)
        assert agg["overall_score_std"] == pytest.approx(statistics.stdev(overall), rel=1e-12)
        assert agg["assigned_score_mean"] == pytest.approx(np.mean(assigned), rel=1e-12)
        assert agg["assigned_score_std"] == pytest.approx(statistics.stdev(assigned), rel=1e-12)
        mean_rates = np.mean([r["overall_rates"] for r in per_seed], 0)
        np.testing.assert_allclose(agg["overall_rates"], mean_rates, rtol=1e-12)
        np.testing.assert_allclose(agg["assigned_rates"],
                                   np.mean([r["assigned_rates"] for r in per_seed], 0),
                                   rtol=1e-12)
        assert agg["score_of_mean_overall_rates"] == pytest.approx(
            metrics.crafter_score(mean_rates))
        assert agg["episodes"] == 3 * 45
    # Sorted by mean Overall score, as Figure 4.
    md = (tmp_path / "out" / "report.md").read_text()
    scores = table_rows(md, "## Overall and Assigned scores")
    means = {s: data["strategies"][s]["overall_score_mean"] for s in STRATS}
    assert [row[0].strip("`") for row in scores] == sorted(STRATS, key=lambda s: -means[s])
    assert means["nr"] < min(means["cpa"], means["ac"])  # built with lower success rates
    for row in scores:
        agg = data["strategies"][row[0].strip("`")]
        assert row[4] == f"{agg['overall_score_mean']:.2f} ± {agg['overall_score_std']:.2f}"
        assert row[5] == f"{agg['assigned_score_mean']:.2f} ± {agg['assigned_score_std']:.2f}"


def test_per_task_table_has_the_paper_layout(sweep, tmp_path):
    root, _ = sweep
    data = report.write_report([root], tmp_path / "out", curves="none")
    md = (tmp_path / "out" / "report.md").read_text()
    part = md.split("## Per-task success (Appendix A)", 1)[1]
    header = next(line for line in part.splitlines() if line.startswith("| Achievements"))
    # Columns in the paper's Appendix A order (nr, aa, cpa, fc, ac, all) for those present.
    assert re.findall(r"\(`(\w+)`\)", header) == ["nr", "cpa", "ac"]
    assert "Fractions of episodes" in part
    rows = table_rows(md, "## Per-task success (Appendix A)")
    assert [r[0] for r in rows] == [n.replace("_", " ") for n in TASKS]
    for j, row in enumerate(rows):
        for c, s in enumerate(["nr", "cpa", "ac"], 1):
            assert row[c] == f"{data['strategies'][s]['overall_rates'][j] / 100:.4f}"


def test_running_runs_and_covered_steps(sweep, tmp_path):
    root, _ = sweep
    data = report.write_report([root], tmp_path / "out", curves="none")
    by = {(r["strategy"], r["seed"]): r for r in data["runs"]}
    assert by["ac", 2]["status"] == "running" and by["ac", 2]["run_env_steps"] is None
    assert by["nr", 0]["status"] == "finished"
    for (s, seed), r in by.items():
        lines = runlog.read_stats(root / f"{s}-seed{seed}" / runlog.STATS)
        assert r["covered_env_steps"] == lines[-1]["env_step"]
        assert r["episodes"] == 45
    md = (tmp_path / "out" / "report.md").read_text()
    runs = table_rows(md, "## Runs")
    ac2 = next(row for row in runs if row[0] == "ac" and row[1] == "2")
    assert ac2[-1].startswith("running (last write ") and ac2[6] == "—"
    assert ac2[5].startswith(f"{by['ac', 2]['covered_env_steps']:,}") and "% of" in ac2[5]


def test_a_run_without_summary_that_stopped_writing_is_flagged(tmp_path):
    write_synthetic_run(tmp_path / "r", "nr", 0, 5, finished=None)
    old = time.time() - 2 * 3600
    for p in (tmp_path / "r").iterdir():
        os.utime(p, (old, old))
    data = report.write_report([tmp_path / "r"], tmp_path / "out", curves="none")
    assert data["runs"][0]["status"] == "running"
    assert data["runs"][0]["last_write_age_s"] > 7000
    rows = table_rows((tmp_path / "out" / "report.md").read_text(), "## Runs")
    assert rows[0][-1] == "no summary, last write 2.0 h ago: crashed or stalled?"


def test_steps_cut_is_respected(sweep, tmp_path):
    root, summaries = sweep
    cut = 3000
    data = report.write_report([root], tmp_path / "out", steps=cut, curves="none")
    for s in STRATS:
        overall = []
        for seed in SEEDS:
            lines = runlog.read_stats(root / f"{s}-seed{seed}" / runlog.STATS)
            n = sum(line["env_step"] <= cut for line in lines)
            assert 0 < n < 45
            run = next(r for r in data["runs"] if (r["strategy"], r["seed"]) == (s, seed))
            assert run["episodes"] == n and run["covered_env_steps"] <= cut
            overall.append(metrics.scores(summaries[s, seed][:n])["overall_score"])
        assert data["strategies"][s]["overall_scores"] == pytest.approx(overall, rel=1e-12)
    assert "ended by env step 3,000" in (tmp_path / "out" / "report.md").read_text()


def test_episodes_past_a_runs_budget_are_not_counted(tmp_path):
    """As in summary.json: lines stamped past a run's budget (the runtime's last grant passed
    it until the twenty-second session; other tools) are not scored, with or without --steps
    (a larger --steps does not lift the run's own budget)."""
    write_synthetic_run(tmp_path / "r", "nr", 0, 10, steps=1, finished=None)
    lines = runlog.read_stats(tmp_path / "r" / runlog.STATS)
    budget = lines[6]["env_step"] + 1  # 7 episodes end by the budget, 3 past it
    info = runlog.read_run_info(tmp_path / "r")
    runlog.write_run_info(tmp_path / "r", {**info, "steps": budget})
    for steps in (None, 10 * budget):
        run = report.load_run(tmp_path / "r", steps)
        assert len(run.train) == 7 and run.covered == lines[6]["env_step"]
    assert len(report.load_run(tmp_path / "r", lines[2]["env_step"]).train) == 3


def test_a_report_of_a_live_run_survives_its_atomic_writes(tmp_path, monkeypatch):
    """The driver rewrites state.json every 0.5 s through a temporary file: one listed and
    then renamed away before its stat is skipped (it failed the whole report)."""
    write_synthetic_run(tmp_path / "r", "nr", 0, 3, finished=None)
    run = report.load_run(tmp_path / "r")
    real = Path.iterdir

    def iterdir(self):
        yield self / ".state.json.gone.tmp"  # renamed away before the stat
        yield from real(self)

    monkeypatch.setattr(Path, "iterdir", iterdir)
    assert 0 <= run.last_write_age_s < 3600


def test_eval_episodes_are_reported_separately(sweep, tmp_path):
    root, _ = sweep
    data = report.write_report([root], tmp_path / "out", curves="none")
    assert list(data["eval"]) == ["cpa"]
    assert data["eval"]["cpa"]["episodes"] == 3 * 4
    evals = [runlog.read_stats(root / f"cpa-seed{seed}" / runlog.EVAL_STATS) for seed in SEEDS]
    want = [metrics.scores(runlog.summaries_from_stats(e, TASKS))["overall_score"]
            for e in evals]
    assert data["eval"]["cpa"]["overall_scores"] == pytest.approx(want)
    # Training numbers are untouched by evaluation episodes.
    assert data["strategies"]["cpa"]["episodes"] == 3 * 45
    md = (tmp_path / "out" / "report.md").read_text()
    assert "## Greedy evaluation episodes (not training episodes)" in md
    assert (tmp_path / "out" / "eval_scores.png").is_file()
    assert "![Greedy evaluation scores per strategy](eval_scores.png)" in md


def test_plots_are_valid_pngs_and_curves_omit_never_completed_tasks(tmp_path):
    run = tmp_path / "one"
    runlog.write_run_info(run, runlog.make_run_info("fc", 0, {}, "test", 10_000, TASKS))
    rng = np.random.default_rng(0)
    p = np.zeros(len(TASKS))
    p[[TASKS.index("wake_up"), TASKS.index("collect_wood")]] = 0.02
    recs = [synthetic_record(rng, p, 120) for _ in range(30)]
    with runlog.StatsWriter(run / runlog.STATS) as w:
        for i, r in enumerate(recs):
            w.write(runlog.episode_stats(r, None, TASKS, 120 * (i + 1), i))
    data = report.write_report([run], tmp_path / "out", window=10)
    assert data["plots"]["curve_tasks"] == {"one": ["collect_wood", "wake_up"]}
    for name in ("scores.png", "per_task.png", "curve-one.png"):
        w, h = png_size(tmp_path / "out" / name)
        assert w > 200 and h > 200
    assert "![one](curve-one.png)" in (tmp_path / "out" / "report.md").read_text()
    # One seed: no std, said so.
    assert data["strategies"]["fc"]["overall_score_std"] is None
    assert "(one seed)" in (tmp_path / "out" / "report.md").read_text()

    # Rolling success against a brute-force window.
    loaded = report.load_run(run)
    steps, rates = report.rolling_success(loaded, 10)
    done = np.stack([metrics.episode_summary(r)["completed"] for r in recs])
    for i in (0, 5, 9, 10, 29):
        np.testing.assert_allclose(rates[i], 100 * done[max(0, i - 9): i + 1].mean(0))
    assert steps.tolist() == [120 * (i + 1) for i in range(30)]


def test_a_report_that_fails_mid_write_leaves_the_earlier_one_whole(tmp_path, monkeypatch):
    """report.md and the plots are written atomically, as report.json: a write that fails
    (a full disk here; a SIGKILL alike) leaves the earlier report's files as they were and no
    temporary file (report.md was written in place and could be cut mid-row)."""
    import mtd.atomic

    runs = [tmp_path / "nr-0", tmp_path / "cpa-0"]
    write_synthetic_run(runs[0], "nr", 0, 20)
    write_synthetic_run(runs[1], "cpa", 0, 20)
    out = tmp_path / "out"
    report.write_report(runs[:1], out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert {"report.md", "report.json", "scores.png", "per_task.png"} <= set(before)

    def full(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(mtd.atomic.os, "fsync", full)
    with pytest.raises(OSError, match="No space left"):
        report.write_report(runs, out)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    monkeypatch.undo()
    report.write_report(runs, out)  # and the next report replaces them
    assert "cpa" in (out / "report.md").read_text()


def test_strategy_spellings_group_together_and_empty_runs_are_listed(tmp_path):
    write_synthetic_run(tmp_path / "a", "cpa", 0, 10)
    write_synthetic_run(tmp_path / "b", "CPA", 1, 10)
    write_synthetic_run(tmp_path / "c", "NaFc+FaFc+PaNc+PaFc", 2, 10)
    write_synthetic_run(tmp_path / "d", "PaFc+NaFc", 0, 10)
    runlog.write_run_info(tmp_path / "e", runlog.make_run_info("nr", 0, {}, "test", 100, TASKS))
    data = report.write_report([tmp_path], tmp_path / "out", curves="none")
    assert data["strategies"]["cpa"]["seeds"] == [0, 1, 2]
    assert list(data["strategies"]) == ["cpa", "NaFc+PaFc"]  # paper strategies first
    md = (tmp_path / "out" / "report.md").read_text()
    assert "Runs without training episodes yet" in md and "`e`" in md


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "mtd.report", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def test_cli_writes_the_report_and_refuses_non_run_dirs(sweep, tmp_path):
    root, _ = sweep
    out = tmp_path / "out"
    proc = run_cli(root / "nr-seed0", root / "cpa-seed0", "--out", out, "--curves", "none")
    assert proc.returncode == 0, proc.stderr
    assert "2 runs" in proc.stdout and (out / "report.md").is_file()
    assert json.loads((out / "report.json").read_text())["runs"][0]["strategy"] == "nr"

    (tmp_path / "empty").mkdir()
    for bad in (tmp_path / "empty", tmp_path / "missing"):
        proc = run_cli(bad, "--out", tmp_path / "x")
        assert proc.returncode == 2
        assert proc.stderr.count("\n") == 1, proc.stderr
        assert "not a run directory" in proc.stderr or "does not exist" in proc.stderr
        assert not (tmp_path / "x").exists()
    proc = run_cli(root, "--out", tmp_path / "x", "--steps", "0")
    assert proc.returncode == 2 and "--steps must be positive" in proc.stderr
    # runs/* also picks up strays (a lock file, an empty folder): skipped with a warning
    # beside real runs; a path that does not exist is still refused (a typo)
    (tmp_path / "stray.txt").write_text("")
    proc = run_cli(root / "nr-seed0", tmp_path / "empty", tmp_path / "stray.txt",
                   "--out", tmp_path / "y", "--curves", "none")
    assert proc.returncode == 0, proc.stderr
    assert "(1 run, 1 strategy with episodes)" in proc.stdout
    assert proc.stderr.count("warning: skipped ") == 2, proc.stderr
    proc = run_cli(root / "nr-seed0", tmp_path / "missing", "--out", tmp_path / "z")
    assert proc.returncode == 2 and "missing does not exist" in proc.stderr
    assert not (tmp_path / "z").exists()


def test_runs_with_different_task_sets_are_refused(tmp_path):
    write_synthetic_run(tmp_path / "a", "nr", 0, 5)
    runlog.write_run_info(tmp_path / "b", runlog.make_run_info("nr", 1, {}, "t", 10,
                                                              TASKS[:4]))
    with pytest.raises(runlog.RunDirError, match="different task sets") as err:
        report.build_report([tmp_path])
    message = str(err.value)  # names both runs and where they differ
    assert f"{str(tmp_path / 'a')!r} has {len(TASKS)} tasks, {str(tmp_path / 'b')!r} has 4" \
        in message, message
    swapped = [*TASKS[:3], TASKS[4], TASKS[3], *TASKS[5:]]  # same length, order differs
    runlog.write_run_info(tmp_path / "b", runlog.make_run_info("nr", 1, {}, "t", 10, swapped))
    with pytest.raises(runlog.RunDirError) as err:
        report.build_report([tmp_path])
    assert f"task 3 is {TASKS[3]!r} in {str(tmp_path / 'a')!r} and {TASKS[4]!r} in " \
        f"{str(tmp_path / 'b')!r}" in str(err.value), str(err.value)


def test_a_report_into_an_earlier_reports_folder_removes_its_stale_plots(tmp_path):
    """report.md and report.json are rewritten; the curves of runs no longer reported were
    left beside them. Only files the earlier report.json lists are removed."""
    write_synthetic_run(tmp_path / "runs" / "a", "nr", 0, 10)
    write_synthetic_run(tmp_path / "runs" / "b", "cpa", 0, 10)
    out = tmp_path / "out"
    first = report.write_report([tmp_path / "runs"], out)
    assert sorted(first["plots"]["curves"].values()) == ["curve-a.png", "curve-b.png"]
    (out / "mine.png").write_bytes(b"not a report's")
    (out / "curve-b.png").unlink()
    (out / "curve-b.png").mkdir()  # a listed name that is no file now: left, no error
    second = report.write_report([tmp_path / "runs" / "a"], out, curves="none")
    assert second["plots"]["curves"] == {}
    assert sorted(p.name for p in out.iterdir()) == ["curve-b.png", "mine.png", "per_task.png",
                                                     "report.json", "report.md", "scores.png"]


def test_report_out_must_be_a_folder(tmp_path):
    write_synthetic_run(tmp_path / "a", "nr", 0, 5)
    (tmp_path / "afile").write_text("kept")
    proc = run_cli(tmp_path / "a", "--out", tmp_path / "afile")
    assert proc.returncode == 2
    assert f"the report folder {str(tmp_path / 'afile')!r} is a file: give a folder" in proc.stderr
    assert (tmp_path / "afile").read_text() == "kept"


def test_failed_runs_and_mixed_budgets_or_seeds_are_marked(tmp_path):
    """A run whose summary.json holds an error, or that the sweep saw fail (no summary: it
    was reported as running), is marked failed; a strategy whose runs mix budgets or repeat a
    seed gets a warning, since its mean would average unlike runs."""
    write_synthetic_run(tmp_path / "a", "cpa", 0, 5, steps=200_000)
    write_synthetic_run(tmp_path / "b", "cpa", 0, 5, steps=1_000_000)  # seed 0 again
    write_synthetic_run(tmp_path / "c", "nr", 0, 5, finished=None)
    write_synthetic_run(tmp_path / "d", "nr", 1, 5, finished=False)
    summary = json.loads((tmp_path / "d" / "summary.json").read_text())
    summary["error"] = "env actor 0 failed: FileExistsError: [Errno 17] File exists"
    (tmp_path / "d" / "summary.json").write_text(json.dumps(summary))
    data = report.write_report([tmp_path / n for n in "abcd"], tmp_path / "out",
                               curves="none", failed={tmp_path / "c": "exit 3"})
    status = {Path(r["path"]).name: r["status"] for r in data["runs"]}
    assert status["c"] == "failed: exit 3"
    assert status["d"] == ("failed: env actor 0 failed: FileExistsError: [Errno 17] File "
                           "exists")
    assert status["a"] == status["b"] == "finished"
    md = (tmp_path / "out" / "report.md").read_text()
    assert "strategies cpa mix runs of different budgets" in md
    assert "strategies cpa hold several runs of one seed" in md
    assert "nr mix runs of different budgets" not in md


def test_the_mixed_config_warning_compares_configs_not_their_names(tmp_path):
    """Two `paper` runs of other --set values were averaged without a word, while `paper`
    and `configs/paper.yaml` (one file) got a warning."""
    write_synthetic_run(tmp_path / "a", "cpa", 0, 5, config_name="paper",
                        config={"run": {"train_every": 5}, "replay": {"batch": 16}})
    write_synthetic_run(tmp_path / "b", "cpa", 1, 5, config_name="paper",
                        config={"run": {"train_every": 10}, "replay": {"batch": 16}})
    write_synthetic_run(tmp_path / "c", "nr", 0, 5, config_name="paper",
                        config={"run": {"train_every": 5, "device": "cuda"}})
    write_synthetic_run(tmp_path / "d", "nr", 1, 5, config_name="configs/paper.yaml",
                        config={"run": {"train_every": 5, "device": "cpu",
                                        "learner_threads": 2}})  # where, not what: alike
    report.write_report([tmp_path / n for n in "abcd"], tmp_path / "out", curves="none")
    md = (tmp_path / "out" / "report.md").read_text()
    assert "strategies cpa (run.train_every) mix runs of different configs" in md, md
    assert "nr (" not in md


def test_a_run_of_a_strategy_launches_now_refuse_is_still_reported(tmp_path, capsys):
    """read_run_info's strategy check is the launch's and the sweep's: a report of a folder
    holding one run of strategy ' ' (accepted until the twenty-first session) refused the
    whole folder, and custom sets without PaFc printed Python's UserWarning."""
    import warnings

    write_synthetic_run(tmp_path / "a", "cpa", 0, 5)
    write_synthetic_run(tmp_path / "b", "NaFc", 0, 5)
    info = json.loads((tmp_path / "a" / "run.json").read_text())
    (tmp_path / "a" / "run.json").write_text(json.dumps({**info, "strategy": " "}))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any warning fails the test
        data = report.write_report([tmp_path / "a", tmp_path / "b"], tmp_path / "out",
                                   curves="none")
    assert len(data["runs"]) == 2
    with pytest.raises(runlog.RunDirError, match="strategy ' ' is not one"):
        runlog.read_run_info(tmp_path / "a", strategy=True)


def test_runs_of_other_budgets_cut_at_one_steps_get_no_budget_warning(tmp_path):
    """With --steps at or below every budget the runs are scored over one budget; the
    warning still told the user to pass --steps."""
    write_synthetic_run(tmp_path / "a", "cpa", 0, 5, steps=200_000)
    write_synthetic_run(tmp_path / "b", "cpa", 1, 5, steps=1_000_000)
    report.write_report([tmp_path / "a", tmp_path / "b"], tmp_path / "out", curves="none",
                        steps=200_000)
    assert "mix runs of different budgets" not in (tmp_path / "out" / "report.md").read_text()
    report.write_report([tmp_path / "a", tmp_path / "b"], tmp_path / "out2", curves="none",
                        steps=500_000)  # 200k and 500k: unlike
    assert "cpa mix runs of different budgets" in (tmp_path / "out2" / "report.md").read_text()


def test_evaluation_episodes_are_cut_at_the_step_limit_too(tmp_path):
    """RP7 (report docstring / load_run: a run is scored over the episodes that ended by
    ``steps``; summary.json cuts its eval block the same way)."""
    from mtd import report, runlog

    write_synthetic_run(tmp_path / "r", "cpa", 0, 6, eval_episodes=3, finished=None)
    last = runlog.read_stats(tmp_path / "r" / runlog.STATS)[-1]["env_step"]  # evals end here
    assert len(report.load_run(tmp_path / "r").evals) == 3
    run = report.load_run(tmp_path / "r", steps=last - 1)
    assert run.evals == [] and run.eval_result is None
    assert 0 < len(run.train) < 6


def test_score_of_the_mean_assigned_rates(tmp_path):
    """RP8: ``score_of_mean_assigned_rates`` is the Crafter score of the seed-mean Assigned
    rates (and differs from that of the Overall rates)."""
    from mtd import metrics, report

    for seed in (0, 1):
        write_synthetic_run(tmp_path / f"ac-seed{seed}", "ac", seed, 30)
    runs, agg, _ = report.build_report([tmp_path])
    a = agg["ac"]
    mean_assigned = np.mean([r.result["assigned_rates"] for r in runs], 0)
    assert a["score_of_mean_assigned_rates"] == pytest.approx(metrics.crafter_score(mean_assigned))
    assert a["score_of_mean_assigned_rates"] != pytest.approx(a["score_of_mean_overall_rates"])


def test_strategies_of_other_budgets_or_configs_and_partial_runs_are_named(tmp_path, capsys):
    """The scores table ranks strategies: a 200k-step nr beside a 1M-step cpa of another
    train_every, and a run stopped at a fraction of its budget counted as a full seed, passed
    without a word (a review, twenty-fourth session). report.md, report.json and stderr say
    so now; alike strategies of finished runs get no warning."""
    write_synthetic_run(tmp_path / "nr0", "nr", 0, 5, steps=200_000)
    for seed in (0, 1):
        write_synthetic_run(tmp_path / f"cpa{seed}", "cpa", seed, 5, steps=1_000_000,
                            config={"run": {"train_every": 10}}, finished=seed == 0)
    paths = [str(tmp_path / n) for n in ("nr0", "cpa0", "cpa1")]
    assert report.main(paths + ["--out", str(tmp_path / "out"), "--curves", "none"]) == 0
    md = (tmp_path / "out" / "report.md").read_text()
    assert ("the strategies were run with different configs (run.train_every differ between "
            "strategies)") in md
    assert ("the strategies are scored over different budgets (nr 200,000, cpa 1,000,000 env "
            "steps)") in md
    assert re.search(r"runs `cpa1` \(0 % of 1,000,000\) have not covered the budget", md)
    warnings = json.loads((tmp_path / "out" / "report.json").read_text())["warnings"]
    assert len(warnings) == 3
    assert capsys.readouterr().err.count("warning: ") == 3
    # the same strategies over one config and budget, all finished: nothing to say
    for name, strategy in (("a", "nr"), ("b", "cpa")):
        write_synthetic_run(tmp_path / name, strategy, 0, 5, steps=200_000)
    data = report.write_report([tmp_path / "a", tmp_path / "b"], tmp_path / "out2",
                               curves="none")
    assert data["warnings"] == []
    # cut at --steps below every budget, the budgets are one
    data = report.write_report(paths[:2], tmp_path / "out3", curves="none", steps=100_000)
    assert not any("budgets" in w for w in data["warnings"]), data["warnings"]


def test_a_run_past_the_steps_it_is_scored_at_is_not_partial(tmp_path):
    """A stage report at --steps 1500 of runs stopped (or still running) at ~3,000 steps
    called them partial (97 % of 1,500): their last counted episode ends before 1,500. What
    counts is the steps the run took (summary.json, state.json, its last episode)."""
    write_synthetic_run(tmp_path / "a", "nr", 0, 20, steps=1_000_000, finished=False)
    write_synthetic_run(tmp_path / "b", "nr", 1, 20, steps=1_000_000, finished=None)
    runlog.atomic_write_json(tmp_path / "b" / runlog.STATE, {"env_steps": 3100, "updates": 5})
    data = report.write_report([tmp_path / "a", tmp_path / "b"], tmp_path / "out",
                               curves="none", steps=1500)
    assert data["warnings"] == []
    assert "% of" not in (tmp_path / "out" / "report.md").read_text()
    runlog.atomic_write_json(tmp_path / "b" / runlog.STATE, {"env_steps": 1200, "updates": 5})
    (tmp_path / "b" / runlog.STATS).write_text(  # its episodes so far end by step 1,200
        "".join(line for line in (tmp_path / "b" / runlog.STATS).read_text().splitlines(True)
                if json.loads(line)["env_step"] <= 1200))
    data = report.write_report([tmp_path / "a", tmp_path / "b"], tmp_path / "out2",
                               curves="none", steps=1500)
    assert len(data["warnings"]) == 1 and "`b` (80 % of 1,500)" in data["warnings"][0]


def test_keys_older_runs_do_not_record_are_not_called_differences(tmp_path):
    """A run of older code has no value for a newer key: it was taken for a different
    config (``None`` against ``False``); it is named as unrecorded instead."""
    write_synthetic_run(tmp_path / "a", "nr", 0, 5, config={"run": {"train_every": 5}})
    write_synthetic_run(tmp_path / "b", "cpa", 0, 5,
                        config={"run": {"train_every": 5, "eval_state_mean": False}})
    data = report.write_report([tmp_path / "a", tmp_path / "b"], tmp_path / "out",
                               curves="none")
    assert data["warnings"] == ["some runs' run.json does not record run.eval_state_mean (runs "
                                "of older code, whose default may have differed): the configs "
                                "cannot be compared there."]


def test_a_folder_of_runs_beside_runs_is_named_not_dropped(tmp_path):
    """`mtd.report runs` with runs/cpa-0 and runs/sweep/nr-seed{0,1}: the sweep's runs were
    left out without a word."""
    write_synthetic_run(tmp_path / "runs" / "cpa-0", "cpa", 0, 5)
    for seed in (0, 1):
        write_synthetic_run(tmp_path / "runs" / "sweep" / f"nr-seed{seed}", "nr", seed, 5)
    (tmp_path / "runs" / "logs").mkdir()  # no runs in it: nothing to say
    proc = run_cli(tmp_path / "runs", "--out", tmp_path / "out", "--curves", "none")
    assert proc.returncode == 0, proc.stderr
    assert "(1 run, 1 strategy with episodes)" in proc.stdout
    assert proc.stderr.count("warning: ") == 1, proc.stderr
    assert (f"warning: skipped {tmp_path / 'runs' / 'sweep'}: holds run directories one "
            "level down") in proc.stderr
    proc = run_cli(tmp_path / "runs", tmp_path / "runs" / "sweep", "--out", tmp_path / "out2",
                   "--curves", "none")
    assert "(3 runs, 2 strategies with episodes)" in proc.stdout, proc.stderr
    assert "warning: skipped" not in proc.stderr  # passed too: read, not skipped
    # a folder holding only a folder of runs: the error points at it
    write_synthetic_run(tmp_path / "only" / "sweep" / "nr-seed0", "nr", 0, 5)
    proc = run_cli(tmp_path / "only", "--out", tmp_path / "out3")
    assert proc.returncode == 2
    assert f"(its sub-folder {tmp_path / 'only' / 'sweep'} does: pass that)" in proc.stderr


def test_run_labels_are_unique_and_a_run_given_as_dot_has_its_name(tmp_path, monkeypatch):
    """a/cpa-seed0, b/cpa-seed0 and c/cpa-seed0-2 got labels cpa-seed0, cpa-seed0-2 and
    cpa-seed0-2: one curve overwrote the other. A run given as "." was labelled ""."""
    dirs = [tmp_path / d for d in ("a/cpa-seed0", "b/cpa-seed0", "c/cpa-seed0-2")]
    for d in dirs:
        write_synthetic_run(d, "cpa", 0, 5)
    data = report.write_report(dirs, tmp_path / "out")
    labels = [r["label"] for r in data["runs"]]
    assert len(set(labels)) == 3 and "cpa-seed0-2" in labels, labels
    assert len(data["plots"]["curves"]) == 3
    assert len(list((tmp_path / "out").glob("curve-*.png"))) == 3
    monkeypatch.chdir(dirs[0])
    data = report.write_report(["."], tmp_path / "out2")
    assert data["runs"][0]["label"] == "cpa-seed0"
    assert (tmp_path / "out2" / "curve-cpa-seed0.png").is_file()
