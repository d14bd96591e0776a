"""The task taxonomy (design section 5, paper section 3.2 and Table 1)."""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest

from mtd.replay import STRATEGIES, VARIATIONS, Timing, candidates, parse_strategy, timings
from mtd.replay.taxonomy import (NEVER_INDEX, PAST_COMPLETED, allowed_table, event_indices,
                                 strategy_name, variation_codes)

try:
    from replay_helpers import random_episode
except ImportError:  # tests imported as a package
    from tests.replay_helpers import random_episode

P, F, N = Timing.PAST, Timing.FUTURE, Timing.NEVER

# -- Figure 1 ---------------------------------------------------------------------------------
# Five tasks T1..T5 (indices 0..4). T1 is assigned at reset; T2 is completed (never assigned)
# between A and B; T1 is completed between B and C and T3 assigned; T3 is completed between C
# and D and T4 assigned; T4 is never completed; T5 is never assigned nor completed. The
# episode ends by truncation after D.
#   index:     0  1(A)  2   3(B)  4   5(C)  6   7(D)  8
#   assigned:  T1 T1    T1  T1    T3  T3    T4  T4    T4
#   completes:          T2        T1        T3
FIG1_ASSIGNED = np.array([0, 0, 0, 0, 2, 2, 3, 3, 3], np.int16)
FIG1_COMPLETED = np.zeros((9, 5), bool)
FIG1_COMPLETED[2, 1] = FIG1_COMPLETED[4, 0] = FIG1_COMPLETED[6, 2] = True
POINTS = {"A": 1, "B": 3, "C": 5, "D": 7}

# Per point: (assignment, completion) timing of T1..T5, from the paper's text.
FIG1_TIMINGS = {
    "A": ([P, N, F, F, N], [F, F, F, N, N]),
    "B": ([P, N, F, F, N], [F, P, F, N, N]),
    "C": ([P, N, P, F, N], [P, P, F, N, N]),
    "D": ([P, N, P, P, N], [P, P, P, N, N]),
}
# Per point: the variation of T1..T5 (None = past completed, never a candidate).
FIG1_VARIATIONS = {
    "A": ["PaFc", "NaFc", "FaFc", "FaNc", "NaNc"],
    "B": ["PaFc", None, "FaFc", "FaNc", "NaNc"],
    "C": [None, None, "PaFc", "FaNc", "NaNc"],
    "D": [None, None, None, "PaNc", "NaNc"],
}
# Per strategy and point: candidate tasks (1-based, as in the figure), written out by hand.
FIG1_CANDIDATES = {
    "nr": {"A": [1], "B": [1], "C": [3], "D": [4]},
    "fc": {"A": [1, 2, 3], "B": [1, 3], "C": [3], "D": []},
    "cpa": {"A": [1, 2, 3], "B": [1, 3], "C": [3], "D": [4]},
    "aa": {"A": [1, 3, 4], "B": [1, 3, 4], "C": [3, 4], "D": [4]},
    "ac": {"A": [1, 2, 3, 4], "B": [1, 3, 4], "C": [3, 4], "D": [4]},
    "all": {"A": [1, 2, 3, 4, 5], "B": [1, 3, 4, 5], "C": [3, 4, 5], "D": [4, 5]},
}


@pytest.mark.parametrize("point", POINTS)
def test_figure1_timings(point):
    assignment, completion = timings(FIG1_ASSIGNED, FIG1_COMPLETED, POINTS[point])
    want_a, want_c = FIG1_TIMINGS[point]
    assert list(assignment) == want_a
    assert list(completion) == want_c
    assert all(isinstance(x, Timing) for x in list(assignment) + list(completion))


@pytest.mark.parametrize("point", POINTS)
def test_figure1_variations(point):
    a, c = event_indices(FIG1_ASSIGNED, FIG1_COMPLETED)
    codes = variation_codes(a, c, POINTS[point])
    names = [VARIATIONS[code] if code != PAST_COMPLETED else None for code in codes]
    assert names == FIG1_VARIATIONS[point]


@pytest.mark.parametrize("name", STRATEGIES)
@pytest.mark.parametrize("point", POINTS)
def test_figure1_candidates(name, point):
    got = candidates(name, FIG1_ASSIGNED, FIG1_COMPLETED, POINTS[point])
    assert got.dtype == np.int64
    assert (got + 1).tolist() == FIG1_CANDIDATES[name][point]


def test_figure1_event_indices():
    a, c = event_indices(FIG1_ASSIGNED, FIG1_COMPLETED)
    assert a.tolist() == [0, NEVER_INDEX, 4, 6, NEVER_INDEX]
    assert c.tolist() == [4, 2, 6, NEVER_INDEX, NEVER_INDEX]


def test_boundaries_completion_and_assignment_at_t_are_past():
    # At the completion index of T1 (4) it is PAST-completed; T3, assigned at 4, is PAST-assigned.
    assignment, completion = timings(FIG1_ASSIGNED, FIG1_COMPLETED, 4)
    assert completion[0] is P and assignment[2] is P and completion[2] is F
    # One step earlier, T1 is still future-completed and T3 future-assigned.
    assignment, completion = timings(FIG1_ASSIGNED, FIG1_COMPLETED, 3)
    assert completion[0] is F and assignment[2] is F
    assert candidates("nr", FIG1_ASSIGNED, FIG1_COMPLETED, 4).tolist() == [2]


# -- Table 1 ----------------------------------------------------------------------------------

TABLE1 = {  # rows of paper Table 1, columns in VARIATIONS order
    "nr": [0, 0, 0, 0, 1, 1],
    "fc": [0, 0, 1, 1, 0, 1],
    "cpa": [0, 0, 1, 1, 1, 1],
    "aa": [0, 1, 0, 1, 1, 1],
    "ac": [0, 1, 1, 1, 1, 1],
    "all": [1, 1, 1, 1, 1, 1],
}


def test_strategies_are_table1():
    assert VARIATIONS == ("NaNc", "FaNc", "NaFc", "FaFc", "PaNc", "PaFc")
    assert list(STRATEGIES) == ["nr", "fc", "cpa", "aa", "ac", "all"]
    for name, row in TABLE1.items():
        assert STRATEGIES[name] == frozenset(v for v, on in zip(VARIATIONS, row) if on)
        assert isinstance(STRATEGIES[name], frozenset)
        assert parse_strategy(name) == STRATEGIES[name]
        assert strategy_name(STRATEGIES[name]) == name
        assert allowed_table(name).tolist() == [bool(x) for x in row] + [False]


# -- parsing ----------------------------------------------------------------------------------

def test_all_64_subsets_parse():
    rng = np.random.default_rng(0)
    seen = set()
    for r in range(7):
        for subset in itertools.combinations(VARIATIONS, r):
            tokens = list(subset)
            rng.shuffle(tokens)
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                got = parse_strategy("+".join(tokens))
                again = parse_strategy(frozenset(subset))
                lower = parse_strategy(" + ".join(t.lower() for t in tokens))
            assert got == again == lower == frozenset(subset)
            warned = [w for w in caught if issubclass(w.category, UserWarning)]
            if "PaFc" in subset:
                assert not warned
            else:
                assert len(warned) == 3 and "PaFc" in str(warned[0].message)
            seen.add(got)
    assert len(seen) == 64


def test_names_are_case_insensitive_and_named_sets_do_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert parse_strategy("CPA") == STRATEGIES["cpa"]
        assert parse_strategy(" All ") == STRATEGIES["all"]
        assert parse_strategy("PaFc+PaFc") == frozenset({"PaFc"})


def test_custom_without_pafc_warns():
    with pytest.warns(UserWarning, match=r"NaFc\+PaNc does not replay PaFc"):
        assert parse_strategy("PaNc+NaFc") == frozenset({"PaNc", "NaFc"})
    with pytest.warns(UserWarning, match="is empty and replays nothing"):
        assert parse_strategy("") == frozenset()


def test_a_frozenset_without_pafc_warns_once():
    """A frozenset is taken as parsed, but one that parse_strategy never saw is still warned
    about (design section 5), once."""
    from mtd.replay import taxonomy

    taxonomy._WARNED.discard(frozenset({"FaFc"}))
    with pytest.warns(UserWarning, match="custom strategy FaFc does not replay PaFc"):
        allowed_table(frozenset({"FaFc"}))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        allowed_table(frozenset({"FaFc"}))  # already warned
        allowed_table(STRATEGIES["cpa"])
    with pytest.warns(UserWarning):  # a parsed spec warns at every parse, as before
        parse_strategy("FaFc")


@pytest.mark.parametrize("assigned, completed, match", [
    ([-1, 0, 0], np.zeros((3, 3), bool), r"task indices in \[0, 3\).*values -1 to 0"),
    ([3, 0, 0], np.zeros((3, 3), bool), r"task indices in \[0, 3\).*values 0 to 3"),
    ([1.9, 0, 0], np.zeros((3, 3), bool), "task indices.*float64"),
    ([0, 0, 0], np.zeros(3, bool), r"completed must be an \(N, K\) bool array, got shape \(3,\)"),
    ([0, 0, 0], np.full((3, 3), 0.5), r"completed must be an \(N, K\) bool array"),
    ([0, 0], np.zeros((3, 3), bool), r"assigned must have shape \(3,\)"),
])
def test_event_helpers_refuse_bad_episodes(assigned, completed, match):
    for call in (lambda: event_indices(assigned, completed),
                 lambda: timings(assigned, completed, 0),
                 lambda: candidates("aa", assigned, completed, 0)):
        with pytest.raises(ValueError, match=match):
            call()


@pytest.mark.parametrize("spec", ["bogus", "PaFc+XyZw", "PaFc,NaFc", "+PaFc"])
def test_unknown_strategy_lists_valid_names(spec):
    with pytest.raises(ValueError) as info:
        parse_strategy(spec)
    msg = str(info.value)
    assert "unknown strategy" in msg
    for name in list(STRATEGIES) + list(VARIATIONS):
        assert name in msg
    assert "No Relabel" in msg and "'+'" in msg


@pytest.mark.parametrize("spec,name,expands", [
    ("nr+NaFc", "nr", "PaNc+PaFc"), ("PaFc+AC", "AC", "FaNc+NaFc+FaFc+PaNc+PaFc"),
    (frozenset({"cpa"}), "cpa", "NaFc+FaFc+PaNc+PaFc")])
def test_a_strategy_name_among_variations_is_not_called_unknown(spec, name, expands):
    # it read "'nr' is not a strategy name or variation": it is one, in the wrong place
    with pytest.raises(ValueError) as info:
        parse_strategy(spec)
    msg = str(info.value)
    assert "unknown" not in msg and "not a strategy name" not in msg
    assert f"the strategy name(s) {name!r} cannot go in a '+' set" in msg
    assert f"{name!r} is {expands}" in msg and "No Relabel" in msg


def test_an_empty_name_between_plus_signs_is_named():
    for spec in ("PaFc++NaFc", "PaFc+", "+PaFc"):  # it read "'' is not a strategy name"
        with pytest.raises(ValueError, match="an empty name between '\\+' signs"):
            parse_strategy(spec)
    for spec in (["", "PaFc"], frozenset({""})):
        with pytest.raises(ValueError, match="an empty name in the set"):
            parse_strategy(spec)


def test_bad_strategy_types():
    with pytest.raises(ValueError, match="must be a name"):
        parse_strategy(3)
    with pytest.raises(ValueError, match="abbreviation strings"):
        parse_strategy([1, 2])
    with pytest.raises(ValueError, match="'Bad' is not"):
        parse_strategy(frozenset({"PaFc", "Bad"}))
    with pytest.raises(ValueError, match="unknown strategy"):
        candidates(frozenset({"Nope"}), FIG1_ASSIGNED, FIG1_COMPLETED, 0)


@pytest.mark.parametrize("t", [-1, 9, 2.0, True, None])
def test_bad_time_index(t):
    with pytest.raises(ValueError, match=r"time index t must be an integer in \[0, 9\)"):
        timings(FIG1_ASSIGNED, FIG1_COMPLETED, t)
    with pytest.raises(ValueError, match="time index t"):
        candidates("nr", FIG1_ASSIGNED, FIG1_COMPLETED, t)


def test_event_indices_shape_mismatch():
    with pytest.raises(ValueError, match=r"assigned must have shape \(9,\)"):
        event_indices(FIG1_ASSIGNED[:5], FIG1_COMPLETED)


# -- properties on random episodes that obey the env's rules ----------------------------------

def _brute_timings(assigned, completed, t):
    """Design section 5 written naively, task by task."""
    n, k = completed.shape
    out_a, out_c = [], []
    for j in range(k):
        a_s = [s for s in range(n) if assigned[s] == j]
        c_s = [s for s in range(n) if completed[s, j]]
        out_a.append(N if not a_s else (P if a_s[0] <= t else F))
        out_c.append(N if not c_s else (P if c_s[0] <= t else F))
    return out_a, out_c


def _episodes(count, seed):
    rng = np.random.default_rng(seed)
    for i in range(count):
        k = int(rng.choice([1, 2, 3, 5, 8, 22]))
        yield random_episode(rng, k=k, max_steps=int(rng.integers(1, 80)),
                             p_complete=float(rng.choice([0.05, 0.2, 0.6])),
                             p_death=float(rng.choice([0.0, 0.02, 0.1])))


ALL_SUBSETS = [frozenset(s) for r in range(7) for s in itertools.combinations(VARIATIONS, r)]


def test_properties_on_random_episodes():
    n_exceptional = 0
    for rec in _episodes(250, seed=1):
        assigned, completed = rec["assigned"], rec["task_completed"]
        n, k = completed.shape
        a, c = event_indices(assigned, completed)
        ts = np.arange(n)
        codes = variation_codes(a[None], c[None], ts[:, None])  # (N, K), all t at once
        for t in range(n):
            got_a, got_c = timings(assigned, completed, t)
            want_a, want_c = _brute_timings(assigned, completed, t)
            assert list(got_a) == want_a and list(got_c) == want_c
            past_completed = {j for j in range(k) if want_c[j] is P}
            # No Relabel: exactly the assigned task, except the last entry of an episode in
            # which every task was completed (nothing left to assign).
            nr = candidates("nr", assigned, completed, t).tolist()
            if t == n - 1 and completed.any(0).all():
                assert nr == []
                n_exceptional += 1
            else:
                assert nr == [int(assigned[t])]
            # Vectorised codes equal the scalar classification.
            for j in range(k):
                if want_c[j] is P:
                    assert codes[t, j] == PAST_COMPLETED
                else:
                    v = VARIATIONS[codes[t, j]]
                    assert v[0] == "PFN"[want_a[j]] and v[2] == "PFN"[want_c[j]]
            singles = {v: set(candidates(frozenset({v}), assigned, completed, t).tolist())
                       for v in VARIATIONS}
            # The six variations and past-completed partition the tasks.
            assert sum(len(s) for s in singles.values()) + len(past_completed) == k
            for strategy in ALL_SUBSETS[:: 1 if t % 7 == 0 else 9]:
                got = candidates(strategy, assigned, completed, t)
                assert got.tolist() == sorted(got.tolist())
                want = set().union(*(singles[v] for v in strategy)) if strategy else set()
                assert set(got.tolist()) == want
                assert not past_completed & want
    assert n_exceptional > 0  # the generator does produce all-done episodes


@pytest.mark.parametrize("spec", ["", "  ", [], frozenset()])
def test_training_strategy_refuses_the_empty_set_without_a_warning(spec):
    """An empty strategy has no candidates: a run failed at its first sample, after the
    prefill (a whitespace-only --strategy passed launch's check). Refused, not warned about."""
    import warnings

    from mtd.replay import training_strategy

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match="is empty: it replays no window"):
            training_strategy(spec)
        assert training_strategy("cpa") == parse_strategy("cpa")
        assert training_strategy(["PaFc", "NaFc"]) == frozenset({"PaFc", "NaFc"})
