"""Crafter score, episode summaries, Overall and Assigned scores (design section 9)."""

import numpy as np
import pytest

from mtd import metrics
from mtd.tasks import TASKS

# Appendix A of the paper: per-task success rates (fractions) after 200k steps.
APPENDIX_A = {
    "nr":  [0.0003, 0, 0.2319, 0, 0.6031, 0.0011, 0.4228, 0.0005, 0.0064, 0.0169, 0, 0, 0, 0,
            0, 0.0166, 0.0160, 0, 0.5300, 0.0003, 0.1263, 0.7871],
    "aa":  [0.0003, 0, 0.2341, 0, 0.5549, 0.0006, 0.3438, 0.0006, 0.0095, 0.0081, 0, 0, 0, 0,
            0, 0.0095, 0.0053, 0, 0.4730, 0.0003, 0.0810, 0.7174],
    "cpa": [0.0043, 0, 0.5145, 0, 0.8741, 0.0143, 0.7182, 0.0032, 0.0436, 0.0681, 0.0003, 0, 0,
            0.0006, 0, 0.0970, 0.1311, 0.0009, 0.8313, 0.0057, 0.4660, 0.9158],
    "fc":  [0, 0, 0.4780, 0, 0.8674, 0.0014, 0.4615, 0.0028, 0.0378, 0.0402, 0.0003, 0, 0, 0,
            0, 0.0089, 0.0120, 0, 0.8445, 0.0003, 0.1270, 0.9066],
    "ac":  [0.0020, 0, 0.5042, 0, 0.8300, 0.0123, 0.6586, 0.0036, 0.0185, 0.0454, 0, 0, 0, 0,
            0.0003, 0.0851, 0.1037, 0.0008, 0.8059, 0.0053, 0.3986, 0.9179],
}
FIGURE_4 = {"cpa": 4.2, "ac": 3.76, "fc": 2.68, "nr": 2.16, "aa": 1.9}


@pytest.mark.parametrize("strategy", sorted(FIGURE_4))
def test_paper_figure4_from_appendix_a(strategy):
    rates = 100 * np.array(APPENDIX_A[strategy])
    assert len(rates) == len(TASKS)
    assert metrics.crafter_score(rates) == pytest.approx(FIGURE_4[strategy], abs=0.06)


def test_paper_ordering():
    ranked = sorted(FIGURE_4, key=lambda s: -metrics.crafter_score(100 * np.array(APPENDIX_A[s])))
    assert ranked == ["cpa", "ac", "fc", "nr", "aa"]


def test_crafter_score_edges():
    assert metrics.crafter_score([0.0] * 22) == pytest.approx(0.0)
    assert metrics.crafter_score([100.0] * 22) == pytest.approx(100.0)
    assert metrics.crafter_score([3.0]) == pytest.approx(3.0)
    # geometric mean with an offset of 1: (1+0)*(1+99) -> sqrt(100) - 1 = 9
    assert metrics.crafter_score([0.0, 99.0]) == pytest.approx(9.0)
    with pytest.raises(ValueError, match="percent"):
        metrics.crafter_score([0.5, 120.0])
    with pytest.raises(ValueError, match="non-empty"):
        metrics.crafter_score([])


def make_record(assigned, completions, k=4):
    """assigned: per-entry task list; completions: {entry index: [tasks]}."""
    n = len(assigned)
    completed = np.zeros((n, k), bool)
    for s, tasks in completions.items():
        completed[s, tasks] = True
    reward = completed.astype(np.float32)
    return {"assigned": np.array(assigned, np.int16), "task_completed": completed,
            "task_reward": reward}


def test_episode_summary():
    # entry: 0 1 2 3 4 5 ; task 0 assigned, completed into entry 2 (action at 1 under task 0),
    # then task 2 assigned; task 1 completed off-assignment at 3; task 2 completed at 5 under 2
    rec = make_record([0, 0, 2, 2, 2, 3], {2: [0], 3: [1], 5: [2]})
    s = metrics.episode_summary(rec)
    assert s["completed"].tolist() == [True, True, True, False]
    # task 3, assigned by the last step, had no action taken under it: not assigned
    assert s["assigned"].tolist() == [True, False, True, False]
    assert s["completed_while_assigned"].tolist() == [True, False, True, False]
    assert s["length"] == 5
    assert s["reward"] == pytest.approx(2.0)  # tasks 0 and 2 rewarded under their assignment


def test_completion_on_reassignment_step_counts_for_old_assignment():
    # task 1 completes into entry 2 while task 1 was assigned at entry 1; entry 2 shows task 3
    rec = make_record([1, 1, 3], {2: [1]})
    s = metrics.episode_summary(rec)
    assert s["completed_while_assigned"].tolist() == [False, True, False, False]
    # task 3 completing into entry 2 was not done under assignment 3
    rec = make_record([1, 1, 3], {2: [3]})
    assert not metrics.episode_summary(rec)["completed_while_assigned"][3]


def test_scores_overall_and_assigned():
    eps = [
        make_record([0, 0, 1], {2: [0]}),     # 0 completed while assigned; 1 only at the end
        make_record([0, 0, 0], {1: [1]}),     # 0 assigned not completed; 1 completed unassigned
        make_record([1, 1, 1], {2: [1]}),     # 1 completed while assigned
        make_record([2, 2, 2], {}),           # 2 assigned, nothing
    ]
    out = metrics.scores(metrics.episode_summary(r) for r in eps)
    assert out["episodes"] == 4
    np.testing.assert_allclose(out["overall_rates"], [25, 50, 0, 0])
    # task 1's assignment in the first episode's last entry had no action under it
    assert out["assigned_counts"].tolist() == [2, 1, 1, 0]
    np.testing.assert_allclose(out["assigned_rates"], [50, 100, 0, 0])
    assert out["overall_score"] == pytest.approx(metrics.crafter_score([25, 50, 0, 0]))
    assert out["assigned_score"] == pytest.approx(metrics.crafter_score([50, 100, 0, 0]))
    with pytest.raises(ValueError, match="at least one"):
        metrics.scores([])


def test_assigned_rate_counts_completions_only_in_episodes_where_the_task_was_assigned():
    # Summaries from stats lines (runlog.summaries_from_stats) need not be consistent: the
    # second lists task 0 as completed while assigned although it was never assigned.
    f, t = False, True
    s1 = {"completed": [t, f], "assigned": [t, f], "completed_while_assigned": [t, f]}
    s2 = {"completed": [t, f], "assigned": [f, f], "completed_while_assigned": [t, f]}
    out = metrics.scores([s1, s2])
    assert out["assigned_counts"].tolist() == [1, 0]
    assert out["assigned_rates"].tolist() == [100.0, 0.0]
    assert out["assigned_score"] == pytest.approx(np.sqrt(101.0) - 1.0)
