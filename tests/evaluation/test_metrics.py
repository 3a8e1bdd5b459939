"""The evaluation's arithmetic: oracle, gap closure, accuracy, move statistics, best variant."""

from __future__ import annotations

import pytest

from evaluation.metrics import (
    Outcome,
    accuracy,
    best_by,
    gap_closure,
    move_summary,
    oracle_correct,
    percent,
)


def outcome(
    *, correct: bool = True, closed: bool | None = None, path: tuple[float, ...] = (45.0,)
) -> Outcome:
    return Outcome(
        start_yaw=path[0],
        detected=True,
        correct=correct,
        correct_closed=correct if closed is None else closed,
        moves=len(path) - 1,
        path_yaws=path,
        reason="x",
    )


class TestOracle:
    def test_start_view_is_reachable_at_every_n(self) -> None:
        assert oracle_correct([True], [True], 0)
        assert oracle_correct([True, False], [True, False], 3)
        assert not oracle_correct([False, True], [False], 0)

    def test_n_limits_the_reach_on_each_side(self) -> None:
        plus = [False, False, True]  # correct only after 2 moves of +θ
        minus = [False, False, False, True]  # correct only after 3 moves of -θ
        assert [oracle_correct(plus, minus, n) for n in range(4)] == [False, False, True, True]
        assert [oracle_correct([False], minus, n) for n in range(5)] == [False, False, False, True, True]

    def test_paths_cut_at_the_row_end(self) -> None:
        # A query at the end of its row: no view on the + side at all.
        assert not oracle_correct([False], [False, False], 4)
        assert oracle_correct([False], [False, True], 4)

    def test_monotone_in_n(self) -> None:
        plus, minus = [False, False, False, True], [False, False, True]
        values = [oracle_correct(plus, minus, n) for n in range(6)]
        assert values == sorted(values)

    def test_negative_n(self) -> None:
        with pytest.raises(ValueError):
            oracle_correct([True], [True], -1)


class TestGapClosure:
    def test_values(self) -> None:
        assert gap_closure(active=98.0, static=96.0, oracle=100.0) == pytest.approx(0.5)
        assert gap_closure(active=100.0, static=96.0, oracle=100.0) == pytest.approx(1.0)
        assert gap_closure(active=96.0, static=96.0, oracle=100.0) == pytest.approx(0.0)
        assert gap_closure(active=94.0, static=96.0, oracle=100.0) == pytest.approx(-0.5)

    def test_nothing_to_close(self) -> None:
        assert gap_closure(active=97.0, static=99.0, oracle=99.0) is None
        assert gap_closure(active=97.0, static=99.0, oracle=98.0) is None


def test_accuracy_counts_unknown_as_wrong_unless_closed_set() -> None:
    items = [outcome(), outcome(correct=False, closed=True), outcome(correct=False, closed=False), outcome()]
    assert accuracy(items) == 50.0
    assert accuracy(items, closed_set=True) == 75.0
    assert accuracy([]) == 0.0 and percent(0, 0) == 0.0


class TestMoves:
    def test_towards_and_away(self) -> None:
        o = outcome(path=(45.0, 30.0, 15.0, 30.0))
        assert (o.towards, o.away, o.moves) == (2, 1, 3)
        crossing = outcome(path=(15.0, 0.0, -15.0))  # |yaw| 15 → 0 → 15
        assert (crossing.towards, crossing.away) == (1, 1)

    def test_summary(self) -> None:
        items = [outcome(path=(45.0,)), outcome(path=(45.0, 30.0)), outcome(path=(45.0, 60.0, 75.0))]
        summary = move_summary(items, max_moves=4)
        assert dict(summary.histogram) == {0: 1, 1: 1, 2: 1, 3: 0, 4: 0}
        assert summary.mean == pytest.approx(1.0) and summary.total == 3
        assert summary.towards_pct == pytest.approx(100 / 3) and summary.away_pct == pytest.approx(200 / 3)

    def test_summary_of_nothing(self) -> None:
        summary = move_summary([], max_moves=1)
        assert dict(summary.histogram) == {0: 0, 1: 0}
        assert (summary.mean, summary.towards_pct, summary.away_pct) == (0.0, 0.0, 0.0)


def test_best_by_mean_then_tiebreak_then_name() -> None:
    assert best_by({"a": [90, 92], "b": [91, 91], "c": [80, 99]}, {"a": 1.0, "b": 0.5, "c": 0.1}) == "b"
    assert best_by({"b": [90], "a": [90]}, {}) == "a"
    assert best_by({"x": [95]}, {}) == "x"
    assert best_by({}, {}) is None
