"""The evaluation's arithmetic: accuracy, oracle, gap closure and move statistics (pure, no I/O).

Definitions (the report repeats them):

* **accuracy**: the share of queries whose final decision names the query's identity AND is within the
  recognition threshold (``Decision.recognized``: distance < threshold, FRC > 0). An unknown answer
  (nearest identity beyond the threshold) or no answer (no face ever found) counts wrong. This is what
  the service reports to a robot.
* **closed-set accuracy**: the same without the threshold: the nearest enrolled identity is the answer.
* **oracle at N**: a query counts correct when ANY real view the virtual robot can reach with at most
  N moves of θ in one direction — the start view, or the views after 1..N moves of +θ, or after 1..N
  moves of -θ, along the same identity/series/tilt row, stopping at the row's end — is recognized
  correctly (same rule as accuracy, judged per view). Oracle at N = 0 is the static result. It bounds
  every policy that moves monotonically at most N times and answers from one real view (``max``
  fusion); pooling fusions can in principle exceed it.
* **gap closure**: ``(active - static) / (oracle - static)`` at the same N; None when the oracle does
  not beat static (nothing to close). 1 = as good as the oracle, 0 = no better than not moving,
  negative = worse than not moving.
* **towards / away from frontal**: per move made, whether the labelled |yaw| — or, for a pitch move,
  the labelled |tilt| — decreased / increased (the share of moves that made the view more frontal).
"""

from __future__ import annotations

import itertools
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

__all__ = [
    "MoveSummary",
    "OpenSet",
    "Outcome",
    "accuracy",
    "best_by",
    "gap_closure",
    "move_summary",
    "open_set",
    "oracle_correct",
    "percent",
]


@dataclass(frozen=True, slots=True)
class Outcome:
    """One query's episode under one policy configuration.

    Attributes:
        start_yaw: labelled yaw of the query image (our convention).
        detected: a face was found in the query frame.
        correct: final identity is the query's and within the threshold.
        correct_closed: final (nearest) identity is the query's, threshold ignored.
        moves: moves the robot made.
        path_yaws: labelled yaws of the positions visited, start first.
        reason: the final decision's reason.
        enrolled: the query's identity is in the gallery (False: a stranger).
        named: the final decision names someone (right or wrong).
        path_tilts: labelled tilts of the positions visited, start first (empty: the tilt never changed).
    """

    start_yaw: float
    detected: bool
    correct: bool
    correct_closed: bool
    moves: int
    path_yaws: tuple[float, ...]
    reason: str
    enrolled: bool = True
    named: bool = False
    path_tilts: tuple[float, ...] = ()

    @property
    def pitch_moves(self) -> int:
        """How many of the moves were pitch moves (one axis per move: those that changed the tilt)."""
        return sum(a != b for a, b in itertools.pairwise(self.path_tilts))

    def _steps(self) -> list[tuple[float, float]]:
        """(|angle| before, |angle| after) of each move, on the axis it moved (one axis per move)."""
        tilts = self.path_tilts or (0.0,) * len(self.path_yaws)
        points = list(zip(self.path_yaws, tilts, strict=True))
        return [
            (abs(ya), abs(yb)) if ya != yb else (abs(ta), abs(tb))
            for (ya, ta), (yb, tb) in itertools.pairwise(points)
        ]

    @property
    def towards(self) -> int:
        """Moves after which the labelled |yaw| (|tilt| for a pitch move) was smaller."""
        return sum(after < before for before, after in self._steps())

    @property
    def away(self) -> int:
        """Moves after which the labelled |yaw| (|tilt| for a pitch move) was larger."""
        return sum(after > before for before, after in self._steps())


@dataclass(frozen=True, slots=True)
class OpenSet:
    """Open-set rates of a set of episodes, in percent: enrolled queries named right, strangers named
    (anyone), enrolled queries named as someone else; with the counts behind them."""

    enrolled: int
    strangers: int
    enrolled_named_right: float
    strangers_named: float
    enrolled_named_wrong: float
    accuracy: float  # queries answered right: enrolled named right, strangers answered "unknown"
    enrolled_closed_set: float = 0.0  # enrolled queries whose nearest person is right, named or not


def open_set(outcomes: Sequence[Outcome]) -> OpenSet:
    """:class:`OpenSet` of ``outcomes``.

    >>> r = open_set([Outcome(45, True, True, True, 0, (45,), "static", True, True),
    ...               Outcome(45, True, False, False, 0, (45,), "static", False, True)])
    >>> r.enrolled_named_right, r.strangers_named
    (100.0, 100.0)
    """
    enrolled = [o for o in outcomes if o.enrolled]
    strangers = [o for o in outcomes if not o.enrolled]
    return OpenSet(
        enrolled=len(enrolled),
        strangers=len(strangers),
        enrolled_named_right=percent(sum(o.correct for o in enrolled), len(enrolled)),
        strangers_named=percent(sum(o.named for o in strangers), len(strangers)),
        enrolled_named_wrong=percent(sum(o.named and not o.correct for o in enrolled), len(enrolled)),
        accuracy=percent(
            sum(o.correct for o in enrolled) + sum(not o.named for o in strangers), len(outcomes)
        ),
        enrolled_closed_set=percent(sum(o.correct_closed for o in enrolled), len(enrolled)),
    )


def percent(part: float, whole: float) -> float:
    """``100 * part / whole``, 0 for an empty whole.

    >>> percent(1, 4), percent(0, 0)
    (25.0, 0.0)
    """
    return 100.0 * part / whole if whole else 0.0


def accuracy(outcomes: Sequence[Outcome], *, closed_set: bool = False) -> float:
    """Accuracy in percent (see the module docstring)."""
    hits = sum(o.correct_closed if closed_set else o.correct for o in outcomes)
    return percent(hits, len(outcomes))


def oracle_correct(views_correct: Sequence[bool], minus_side: Sequence[bool], max_moves: int) -> bool:
    """Whether the oracle at N = ``max_moves`` recognizes the query.

    ``views_correct[j]`` says whether the view after ``j`` moves of +θ is recognized correctly
    (``views_correct[0]`` is the start view); ``minus_side[j]`` the same for -θ (``minus_side[0]`` is
    ignored: the start is shared). Both are cut at the row's end, so they may be shorter than N + 1.

    >>> plus, minus = [False, False, True], [False, False]
    >>> oracle_correct(plus, minus, 1), oracle_correct(plus, minus, 2)
    (False, True)
    """
    if max_moves < 0:
        raise ValueError(f"max_moves must be >= 0, got {max_moves}")
    reach = max_moves + 1
    return (
        bool(views_correct[:1] and views_correct[0])
        or any(views_correct[1:reach])
        or any(minus_side[1:reach])
    )


def gap_closure(*, active: float, static: float, oracle: float, eps: float = 1e-9) -> float | None:
    """``(active - static) / (oracle - static)``; None when ``oracle <= static``.

    >>> gap_closure(active=98.0, static=96.0, oracle=100.0)
    0.5
    >>> gap_closure(active=97.0, static=99.0, oracle=99.0) is None
    True
    """
    room = oracle - static
    if room <= eps:
        return None
    return (active - static) / room


@dataclass(frozen=True, slots=True)
class MoveSummary:
    """Moves made over a set of episodes: histogram (moves → episodes), mean, and the share of all
    moves that went towards / away from the frontal view (percent of moves; the rest kept |yaw|);
    ``mean_pitch`` of the moves per episode were pitch moves (the rest, ``mean_yaw``, yaw moves)."""

    histogram: Mapping[int, int]
    mean: float
    total: int
    towards_pct: float
    away_pct: float
    mean_pitch: float = 0.0

    @property
    def mean_yaw(self) -> float:
        return self.mean - self.mean_pitch


def move_summary(outcomes: Iterable[Outcome], *, max_moves: int) -> MoveSummary:
    """Summarise the moves of ``outcomes``; the histogram lists 0..``max_moves`` even when empty.

    >>> s = move_summary([Outcome(45, True, True, True, 1, (45, 30), "confident")], max_moves=2)
    >>> dict(s.histogram), s.mean, s.towards_pct
    ({0: 0, 1: 1, 2: 0}, 1.0, 100.0)
    """
    items = list(outcomes)
    counts = Counter(o.moves for o in items)
    top = max([max_moves, *counts]) if counts else max_moves
    histogram = {m: counts.get(m, 0) for m in range(top + 1)}
    total = sum(o.moves for o in items)
    towards = sum(o.towards for o in items)
    away = sum(o.away for o in items)
    return MoveSummary(
        histogram=histogram,
        mean=total / len(items) if items else 0.0,
        total=total,
        towards_pct=percent(towards, total),
        away_pct=percent(away, total),
        mean_pitch=sum(o.pitch_moves for o in items) / len(items) if items else 0.0,
    )


def best_by(scores: Mapping[str, Sequence[float]], tiebreak: Mapping[str, float]) -> str | None:
    """The key with the highest mean score; ties go to the smaller ``tiebreak`` (e.g. mean moves), then
    the name. None for an empty mapping.

    >>> best_by({"a": [90, 92], "b": [91, 91], "c": [80, 99]}, {"a": 1.0, "b": 0.5, "c": 0.1})
    'b'
    """
    if not scores:
        return None

    def key(name: str) -> tuple[float, float, str]:
        values = scores[name]
        mean = sum(values) / len(values) if values else 0.0
        return (-round(mean, 9), tiebreak.get(name, 0.0), name)

    return min(scores, key=key)
