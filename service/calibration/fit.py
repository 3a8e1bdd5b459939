"""Fit a :class:`~service.calibration.model.ConfidenceModel` on labelled events (pure numpy).

An **event** is one face scored against one gallery: its listed persons (nearest first) with their
distances, its :class:`FaceContext`, and which listed person is the face's identity (None for a
stranger, or when the identity is enrolled but not listed). Every listed person is one training row
(label 1 for the true one), so the model also learns how unlikely a runner-up is.

Procedure (documented in ``docs/results/open-set.md``):

1. Rows are binned by estimated |yaw| (``yaw_edges``); in each bin an L2-regularised logistic regression
   is fitted by Newton's method (IRLS) on the six features of :mod:`service.calibration.model`.
2. The operating table: for each FAR on a log grid, the lowest confidence at which, IN EVERY yaw bin
   AND EVERY image condition (:attr:`Event.condition`: clean, or a degraded copy), the "should not be
   named" events (strangers, and enrolled faces whose nearest listed person is someone else) that
   still reach it are few enough that the 95 % upper (Wilson) bound of their share stays within the
   FAR. Per bin, because strangers seen in profile reach far higher confidences than frontal ones: one
   global cut would spend the whole FAR on profiles. Per condition, because a robot's camera may
   produce any of them: pooled, the many easy negatives of one condition would pay for the false names
   of another (greyscale profiles named strangers at 4.6 % on series 2 with a pooled cut). The upper
   bound leaves room for the next dataset being a little harder than the fit data.
3. ``prior``: the share of events whose nearest listed person is right (the base rate a view's
   evidence is weighed against when a session pools views).
4. The session table, from **episodes** (:class:`Episode`: the views a virtual robot would see of
   one face, in order). A session that moves has not named anyone at its first view; pooling its
   later views (:func:`service.active.fuse`, ``"evidence"``, with this model's α and π) may then name
   someone. For each FAR of the grid, among the episodes whose first view is NOT named at that FAR's
   per-frame cut, the session cut is the lowest confidence above every pooled answer, after any
   move, that names a wrong person or a stranger (and never below the per-frame cut). So on the fit
   data moving never adds a false name: a session names no more strangers than its first view would.
   Without episodes (an operator's photos have no pose rows) the fallback's session table is kept,
   or the per-frame table is used.

Usage::

    model = fit_model(events, version="p04-s1-2026-12-14")
    ece(*answer_confidences(model, held_out))
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from service.active.fusion import fuse
from service.active.observation import ViewScore
from service.calibration.model import FEATURE_NAMES, ConfidenceModel, FaceContext, features

__all__ = [
    "DEFAULT_FAR_GRID",
    "DEFAULT_YAW_EDGES",
    "Episode",
    "EpisodeView",
    "Event",
    "answer_confidences",
    "ece",
    "fit_logistic",
    "fit_model",
    "reliability",
]

DEFAULT_YAW_EDGES: tuple[float, ...] = (20.0, 40.0)
#: FARs the operating table holds (log-spaced 1e-4 .. 0.3).
DEFAULT_FAR_GRID: tuple[float, ...] = tuple(float(f) for f in np.geomspace(1e-4, 0.3, 25))


@dataclass(frozen=True, slots=True)
class Event:
    """One face against one gallery (see the module docstring). ``truth``: index in ``distances`` of
    the face's identity, or None (stranger or not listed); ``condition``: the image condition the face
    was seen under (e.g. a degradation's name; the operating point must hold in each)."""

    distances: tuple[float, ...]
    ctx: FaceContext
    truth: int | None
    condition: str = ""

    def __post_init__(self) -> None:
        if list(self.distances) != sorted(self.distances):
            raise ValueError("event distances must be sorted, nearest first")
        if self.truth is not None and not 0 <= self.truth < len(self.distances):
            raise ValueError("truth must index distances")


@dataclass(frozen=True, slots=True)
class EpisodeView:
    """One view of an episode: the listed persons ``(person, distance)``, nearest first, and the face's
    context."""

    listed: tuple[tuple[str, float], ...]
    ctx: FaceContext


@dataclass(frozen=True, slots=True)
class Episode:
    """The views a virtual robot sees of one face, in order (the first is the session's first frame),
    and the face's identity (None: a stranger)."""

    views: tuple[EpisodeView, ...]
    identity: str | None

    def __post_init__(self) -> None:
        if len(self.views) < 2:
            raise ValueError("an episode needs a first view and at least one view after a move")


#: Episodes ignore the embedder's threshold (FRC > 0 also bounds a served answer): scoring them with
#: the largest L2 distance between unit vectors keeps every pooled answer eligible, the cautious side.
_EPISODE_THRESHOLD = 2.0


def fit_logistic(x: np.ndarray, y: np.ndarray, *, ridge: float = 1e-3, iterations: int = 50) -> np.ndarray:
    """Weights (then bias) of a logistic regression by Newton's method with an L2 penalty (bias free).

    Features are standardised inside the fit so one ``ridge`` suits every scale; the returned weights
    apply to the raw features.
    """
    if len(x) == 0:
        raise ValueError("no rows to fit")
    mean = x.mean(axis=0)
    std = x.std(axis=0)
    std[std < 1e-9] = 1.0
    xs = np.hstack([(x - mean) / std, np.ones((len(x), 1))])
    w = np.zeros(xs.shape[1])
    penalty = np.full(xs.shape[1], ridge)
    penalty[-1] = 0.0
    for _ in range(iterations):
        z = np.clip(xs @ w, -30, 30)
        p = 1.0 / (1.0 + np.exp(-z))
        grad = xs.T @ (p - y) / len(x) + penalty * w
        hess = (xs * (p * (1 - p))[:, None]).T @ xs / len(x) + np.diag(penalty + 1e-9)
        step = np.linalg.solve(hess, grad)
        w -= step
        if float(np.max(np.abs(step))) < 1e-8:
            break
    raw = w[:-1] / std
    bias = w[-1] - float(np.sum(w[:-1] * mean / std))
    return np.concatenate([raw, [bias]])


def _rows(events: Sequence[Event]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    xs, ys, yaws = [], [], []
    for ev in events:
        if not ev.distances:
            continue
        x = features(ev.distances, ev.ctx)
        y = np.zeros(len(ev.distances))
        if ev.truth is not None:
            y[ev.truth] = 1.0
        xs.append(x)
        ys.append(y)
        yaws.append(np.full(len(ev.distances), abs(ev.ctx.yaw)))
    if not xs:
        raise ValueError("no event lists any person")
    return np.vstack(xs), np.concatenate(ys), np.concatenate(yaws)


def answer_confidences(model: ConfidenceModel, events: Sequence[Event]) -> tuple[np.ndarray, np.ndarray]:
    """(confidence of the nearest listed person, whether that person is right) per event with a list."""
    conf, right = [], []
    for ev in events:
        if not ev.distances:
            continue
        conf.append(model.confidences(ev.distances, ev.ctx)[0])
        right.append(ev.truth == 0)
    return np.asarray(conf, dtype=np.float64), np.asarray(right, dtype=bool)


def fit_model(
    events: Sequence[Event],
    *,
    version: str,
    fitted_on: str = "",
    yaw_edges: Sequence[float] = DEFAULT_YAW_EDGES,
    far_grid: Sequence[float] = DEFAULT_FAR_GRID,
    evidence_weight: float = 0.5,
    ridge: float = 1e-3,
    fallback: ConfidenceModel | None = None,
    episodes: Sequence[Episode] = (),
) -> ConfidenceModel:
    """Fit the per-bin logistic regressions and the operating tables (see the module docstring).

    A yaw bin without enough rows of both labels (an operator's photos are mostly frontal) keeps
    ``fallback``'s weights for that bin (same ``yaw_edges`` required); without a fallback it is an error.
    """
    x, y, yaw = _rows(events)
    if fallback is not None and tuple(fallback.yaw_edges) != tuple(float(e) for e in yaw_edges):
        raise ValueError("the fallback model must use the same yaw_edges")
    bins = np.searchsorted(np.asarray(yaw_edges, dtype=np.float64), yaw, side="right")
    weights: list[tuple[float, ...]] = []
    for b in range(len(yaw_edges) + 1):
        mask = bins == b
        if int(y[mask].sum()) < len(FEATURE_NAMES) or int((1 - y[mask]).sum()) < len(FEATURE_NAMES):
            if fallback is None:
                raise ValueError(
                    f"yaw bin {b} has too few genuine or impostor rows ({int(mask.sum())} rows): "
                    "the fit data needs both at every pose (or a fallback model)"
                )
            weights.append(tuple(fallback.weights[b]))
            continue
        weights.append(tuple(float(v) for v in fit_logistic(x[mask], y[mask], ridge=ridge)))
    provisional = ConfidenceModel(
        yaw_edges=tuple(float(e) for e in yaw_edges),
        weights=tuple(weights),
        far_table=((0.5, 0.5),),
        session_table=((0.5, 0.5),),
        evidence_weight=evidence_weight,
        prior=0.5,
        version=version,
        fitted_on=fitted_on,
    )
    conf, right = answer_confidences(provisional, events)
    prior = float(np.clip(right.mean(), 1e-4, 1 - 1e-4))
    answer_yaw = np.asarray([abs(e.ctx.yaw) for e in events if e.distances])
    answer_bin = np.searchsorted(np.asarray(yaw_edges, dtype=np.float64), answer_yaw, side="right")
    answer_condition = np.asarray([e.condition for e in events if e.distances])
    if not (~right).any():
        raise ValueError("no event should go unnamed: the fit data needs strangers")
    groups = [
        (~right) & (answer_bin == b) & (answer_condition == c)
        for b in range(len(yaw_edges) + 1)
        for c in sorted(set(answer_condition))
    ]
    table = []
    for far in sorted(far_grid):
        cuts = [0.0]
        for group in groups:
            negatives = np.sort(conf[group])
            if len(negatives) == 0:
                continue
            allowed = _allowed(len(negatives), far)
            cut = negatives[len(negatives) - allowed - 1] if allowed < len(negatives) else 0.0
            cuts.append(float(np.nextafter(cut, 2.0)))
        table.append((float(far), float(min(1.0, max(cuts)))))
    # Confidences must not increase with FAR (ties at the top of a small negative set).
    for i in range(1, len(table)):
        table[i] = (table[i][0], min(table[i][1], table[i - 1][1]))
    model = replace(provisional, far_table=tuple(table), session_table=tuple(table), prior=prior)
    if episodes:
        session = _session_table(model, episodes)
    elif fallback is not None:
        session = [(f, max(c, fallback.session_min_confidence(f))) for f, c in table]
    else:
        return model
    return replace(model, session_table=tuple(session))


def _view_score(model: ConfidenceModel, view: EpisodeView) -> ViewScore:
    confidences = model.confidences([d for _, d in view.listed], view.ctx)
    return ViewScore.from_distances(
        ((p, p, d) for p, d in view.listed), threshold=_EPISODE_THRESHOLD, confidences=confidences
    )


def _session_table(model: ConfidenceModel, episodes: Sequence[Episode]) -> list[tuple[float, float]]:
    """Step 4 of the module docstring, for every FAR of ``model.far_table``."""
    highest_cut = model.far_table[0][1]
    first, worst = [], []  # per episode: first view's confidence; highest false pooled confidence
    for ep in episodes:
        scores = [_view_score(model, v) for v in ep.views]
        if scores[0].confidence >= highest_cut:
            continue  # named at its first view at every FAR of the grid: the session never moves
        false = 0.0
        for n in range(2, len(scores) + 1):
            fused = fuse(scores[:n], "evidence", evidence_weight=model.evidence_weight, prior=model.prior)
            if fused is not None and fused.identity.person_id != ep.identity:
                false = max(false, fused.confidence)
        first.append(scores[0].confidence)
        worst.append(false)
    first_arr, worst_arr = np.asarray(first), np.asarray(worst)
    table = []
    for far, cut in model.far_table:
        moving = worst_arr[first_arr < cut]
        top = float(moving.max()) if len(moving) else 0.0
        table.append((far, min(1.0, max(cut, float(np.nextafter(top, 2.0))))))
    return table


def _allowed(n: int, far: float, *, z: float = 1.645) -> int:
    """The most of ``n`` negatives that may be accepted while the one-sided 95 % Wilson upper bound of
    the accepted share stays ≤ ``far``."""
    best = 0
    for k in range(n + 1):
        p = k / n
        centre = p + z * z / (2 * n)
        spread = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
        if (centre + spread) / (1 + z * z / n) > far:
            break
        best = k
    return best


def reliability(
    confidence: np.ndarray, correct: np.ndarray, *, bins: int = 10
) -> list[tuple[float, float, float, int]]:
    """Per equal-width confidence bin: (low edge, mean confidence, accuracy, count); empty bins skipped."""
    edges = np.linspace(0.0, 1.0, bins + 1)
    index = np.clip(np.searchsorted(edges, confidence, side="right") - 1, 0, bins - 1)
    out = []
    for b in range(bins):
        mask = index == b
        if mask.any():
            out.append(
                (
                    float(edges[b]),
                    float(confidence[mask].mean()),
                    float(correct[mask].mean()),
                    int(mask.sum()),
                )
            )
    return out


def ece(confidence: np.ndarray, correct: np.ndarray, *, bins: int = 10) -> float:
    """Expected calibration error: the count-weighted mean |accuracy - confidence| over the bins.

    >>> round(ece(np.array([0.9, 0.9, 0.1, 0.1]), np.array([True, True, False, False])), 3)
    0.1
    """
    n = len(confidence)
    if n == 0:
        return 0.0
    return sum(c * abs(acc - mean) for _, mean, acc, c in reliability(confidence, correct, bins=bins)) / n
