"""Fit a :class:`~service.calibration.model.ConfidenceModel` on labelled events (pure numpy).

An **event** is one face scored against one gallery of ``enrolled`` persons: its listed persons
(nearest first) with their distances, its :class:`FaceContext` (with the face's embedding, for the
cohort), and which listed person is the face's identity (None for a stranger, or when the identity is
enrolled but not listed).

Procedure (documented in ``docs/results/open-set.md``):

1. **Cohort**: the background population's mean embedding and covariance
   (:func:`background_statistics`, identity-balanced: each person counts once however many photos it
   has). Statistics only; no face template is kept.
2. **Evidence**: every listed person of every event is one row (label 1 for the true one); an
   L2-regularised logistic regression (Newton's method) on :data:`FEATURE_NAMES` gives log-odds in the
   listed sample, and the evidence (log-likelihood ratio) is that minus the log of the genuine : impostor
   ratio among ALL pairs of the events (one genuine pair per enrolled face, every other enrolled person
   an impostor pair), since the listing keeps the nearest persons whatever their label.
3. **Operating table**: for each FAR on a log grid, the lowest posterior at which, in EVERY population
   of the fit data (``Event.condition`` may read ``"population/condition"``), the share of "should not
   be named" events (strangers, and enrolled faces whose nearest listed person is someone else) that
   still reach it, averaged over that population's image conditions × gallery sizes with each group
   weighing the same, stays within the FAR. Balanced over groups, because a robot's camera may produce
   any condition and a deployment may enrol any number of people: pooled, the many easy negatives of
   one group would pay for the false names of another. Held in every population, because a studio of
   look-alike multi-view photos and in-the-wild photos are different deployments.
4. **Session table**, from **episodes** (:class:`Episode`: the views a virtual robot would see of one
   face, in order). Among the episodes whose first view is NOT named at a FAR's per-frame cut (the
   sessions that move), the session cut is the lowest posterior that at most a tenth of that FAR's
   share of them (:data:`SESSION_SHARE`) reach with a pooled answer, after any move, naming a wrong
   person or a stranger (and never below the per-frame cut): moving then adds few false names, and
   only among faces the first view could not name. Without episodes the fallback's session
   table is kept, or the per-frame table is used.

Usage::

    model = fit_model(events, background=(mean, cov), version="lfw+p04-2026-12-18")
    ece(*answer_confidences(model, held_out))
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from service.active.fusion import fuse
from service.active.observation import ViewScore
from service.calibration.model import FEATURE_NAMES, ConfidenceModel, FaceContext, features

__all__ = [
    "DEFAULT_FAR_GRID",
    "Background",
    "Episode",
    "EpisodeView",
    "Event",
    "answer_confidences",
    "background_statistics",
    "ece",
    "fit_logistic",
    "fit_model",
    "reliability",
]

#: FARs the operating table holds (log-spaced 1e-4 .. 0.3).
DEFAULT_FAR_GRID: tuple[float, ...] = tuple(float(f) for f in np.geomspace(1e-4, 0.3, 25))
#: Mean unit embedding and covariance of a background population.
Background = tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]


@dataclass(frozen=True, slots=True)
class Event:
    """One face against one gallery (see the module docstring). ``truth``: index in ``distances`` of
    the face's identity, or None (stranger or not listed); ``condition``: the image condition the face
    was seen under (the operating point must hold in each); ``enrolled``: persons in the gallery."""

    distances: tuple[float, ...]
    ctx: FaceContext
    truth: int | None
    condition: str = ""
    enrolled: int = 0
    samples: tuple[int, ...] | None = None  # each listed person's sample count (None: one each)

    def __post_init__(self) -> None:
        if self.samples is not None and len(self.samples) != len(self.distances):
            raise ValueError("one sample count per listed person")
        if list(self.distances) != sorted(self.distances):
            raise ValueError("event distances must be sorted, nearest first")
        if self.truth is not None and not 0 <= self.truth < len(self.distances):
            raise ValueError("truth must index distances")
        if self.enrolled < len(self.distances):
            object.__setattr__(self, "enrolled", len(self.distances))


@dataclass(frozen=True, slots=True)
class EpisodeView:
    """One view of an episode: the listed persons ``(person, distance)``, nearest first, and the face's
    context."""

    listed: tuple[tuple[str, float], ...]
    ctx: FaceContext
    samples: tuple[int, ...] | None = None  # each listed person's sample count (None: one each)


@dataclass(frozen=True, slots=True)
class Episode:
    """The views a virtual robot sees of one face, in order (the first is the session's first frame),
    the face's identity (None: a stranger) and the persons enrolled in its gallery."""

    views: tuple[EpisodeView, ...]
    identity: str | None
    enrolled: int = 0

    def __post_init__(self) -> None:
        if len(self.views) < 2:
            raise ValueError("an episode needs a first view and at least one view after a move")


#: The share of the target FAR that moving may add among the sessions that move. A tenth, not all of
#: it: on Pointing'04 the fit's episodes (series 1 against series 1) are easier than a robot's next
#: session, and at the full FAR pooled answers named 7 % of series-2 strangers (protocol (e)).
SESSION_SHARE = 0.1
#: Episodes ignore the embedder's threshold (FRC > 0 also bounds a served answer): scoring them with
#: the largest L2 distance between unit vectors keeps every pooled answer eligible, the cautious side.
_EPISODE_THRESHOLD = 2.0


def background_statistics(embeddings: np.ndarray, identities: Sequence[str]) -> Background:
    """Identity-balanced mean and covariance of unit ``embeddings`` (each person weighs 1)."""
    x = np.asarray(embeddings, dtype=np.float64)
    ids = np.asarray(identities)
    if len(x) == 0 or len(x) != len(ids):
        raise ValueError("one identity per embedding, and at least one embedding")
    _, inverse, counts = np.unique(ids, return_inverse=True, return_counts=True)
    w = 1.0 / counts[inverse]
    w /= w.sum()
    mean = w @ x
    centred = x - mean
    cov = (centred * w[:, None]).T @ centred
    return mean, (cov + cov.T) / 2.0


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


def _rows(events: Sequence[Event], cohort: ConfidenceModel) -> tuple[np.ndarray, np.ndarray, float]:
    """Feature rows and labels of every listed person, and log(genuine : impostor) over ALL pairs."""
    xs, ys = [], []
    genuine = impostor = 0
    for ev in events:
        if not ev.distances:
            continue
        d = np.asarray(ev.distances, dtype=np.float64)
        xs.append(features(1.0 - d * d / 2.0, ev.ctx, cohort.cohort(ev.ctx), ev.samples))
        y = np.zeros(len(d))
        if ev.truth is not None:
            y[ev.truth] = 1.0
        ys.append(y)
        genuine += ev.truth is not None
        impostor += ev.enrolled - (ev.truth is not None)
    if not xs:
        raise ValueError("no event lists any person")
    if genuine == 0 or impostor == 0:
        raise ValueError("the fit data needs both genuine and impostor pairs")
    return np.vstack(xs), np.concatenate(ys), math.log(genuine / impostor)


def answer_confidences(model: ConfidenceModel, events: Sequence[Event]) -> tuple[np.ndarray, np.ndarray]:
    """(posterior of the nearest listed person, whether that person is right) per event with a list."""
    conf, right = [], []
    for ev in events:
        if not ev.distances:
            continue
        conf.append(model.confidences(ev.distances, ev.ctx, enrolled=ev.enrolled, samples=ev.samples)[0])
        right.append(ev.truth == 0)
    return np.asarray(conf, dtype=np.float64), np.asarray(right, dtype=bool)


def _size_group(enrolled: int) -> int:
    """Gallery sizes grouped by powers of 4 (8, 32, 128, 512, ...) for the operating table."""
    return round(math.log(max(enrolled, 1), 4))


def fit_model(
    events: Sequence[Event],
    *,
    background: Background,
    version: str,
    fitted_on: str = "",
    far_grid: Sequence[float] = DEFAULT_FAR_GRID,
    evidence_weight: float = 0.5,
    prior: float = 0.5,
    ridge: float = 1e-3,
    fallback: ConfidenceModel | None = None,
    episodes: Sequence[Episode] = (),
) -> ConfidenceModel:
    """Fit the evidence and the operating tables (see the module docstring)."""
    mean, cov = background
    neutral = ((0.5, 0.5),)
    provisional = ConfidenceModel(
        weights=(0.0,) * (len(FEATURE_NAMES) + 1),
        background_mean=tuple(float(v) for v in mean),
        background_cov=tuple(tuple(float(v) for v in row) for row in cov),
        far_table=neutral,
        session_table=neutral,
        evidence_weight=evidence_weight,
        prior=prior,
        version=version,
        fitted_on=fitted_on,
    )
    x, y, log_ratio = _rows(events, provisional)
    if int(y.sum()) < len(FEATURE_NAMES) or int((1 - y).sum()) < len(FEATURE_NAMES):
        raise ValueError(f"too few genuine or impostor rows to fit ({int(y.sum())} genuine, {len(y)} rows)")
    w = fit_logistic(x, y, ridge=ridge)
    w[-1] -= log_ratio
    provisional = replace(provisional, weights=tuple(float(v) for v in w))
    conf, right = answer_confidences(provisional, events)
    if not (~right).any():
        raise ValueError("no event should go unnamed: the fit data needs strangers")
    listed = [e for e in events if e.distances]
    condition = np.asarray([e.condition for e in listed])
    size = np.asarray([_size_group(e.enrolled) for e in listed])
    population = np.asarray([c.split("/", 1)[0] if "/" in c else "" for c in condition])
    table = []
    for far in sorted(far_grid):
        cuts = [0.0]
        for pop in sorted(set(population.tolist())):
            groups = [
                (~right) & (condition == c) & (size == g)
                for c in sorted(set(condition[population == pop].tolist()))
                for g in sorted(set(size.tolist()))
            ]
            cuts.append(_balanced_cut([conf[g] for g in groups if g.any()], far))
        table.append((float(far), max(cuts)))
    # Confidences must not increase with FAR (ties at the top of a small negative set).
    for i in range(1, len(table)):
        table[i] = (table[i][0], min(table[i][1], table[i - 1][1]))
    model = replace(provisional, far_table=tuple(table), session_table=tuple(table))
    if episodes:
        session = _session_table(model, episodes)
    elif fallback is not None:
        session = [(f, max(c, fallback.session_min_confidence(f))) for f, c in table]
    else:
        return model
    return replace(model, session_table=tuple(session))


def _view_score(model: ConfidenceModel, view: EpisodeView, enrolled: int) -> ViewScore:
    confidences = model.confidences(
        [d for _, d in view.listed], view.ctx, enrolled=enrolled, samples=view.samples
    )
    return ViewScore.from_distances(
        ((p, p, d) for p, d in view.listed), threshold=_EPISODE_THRESHOLD, confidences=confidences
    )


def _session_table(model: ConfidenceModel, episodes: Sequence[Episode]) -> list[tuple[float, float]]:
    """Step 4 of the module docstring, for every FAR of ``model.far_table``."""
    highest_cut = model.far_table[0][1]
    first, worst = [], []  # per episode: first view's confidence; highest false pooled confidence
    for ep in episodes:
        enrolled = max(ep.enrolled, max(len(v.listed) for v in ep.views))
        scores = [_view_score(model, v, enrolled) for v in ep.views]
        if scores[0].confidence >= highest_cut:
            continue  # named at its first view at every FAR of the grid: the session never moves
        false = 0.0
        prior = model.person_prior(enrolled)
        for n in range(2, len(scores) + 1):
            fused = fuse(scores[:n], "evidence", evidence_weight=model.evidence_weight, prior=prior)
            if fused is not None and fused.identity.person_id != ep.identity:
                false = max(false, fused.confidence)
        first.append(scores[0].confidence)
        worst.append(false)
    first_arr, worst_arr = np.asarray(first), np.asarray(worst)
    table = []
    for far, cut in model.far_table:
        # Moving sessions may add false names only within SESSION_SHARE of the FAR among the sessions
        # that move (their first view named nobody): the cut is the lowest above all but that many.
        moving = np.sort(worst_arr[(first_arr < cut) & (worst_arr > 0.0)])
        n_moving = int((first_arr < cut).sum())
        allowed = math.floor(far * SESSION_SHARE * n_moving)
        top = float(moving[len(moving) - allowed - 1]) if allowed < len(moving) else 0.0
        table.append((far, min(1.0, max(cut, float(np.nextafter(top, 2.0))))))
    # Keep the table non-increasing in FAR like the per-frame one.
    for i in range(1, len(table)):
        table[i] = (table[i][0], min(table[i][1], table[i - 1][1]))
    return [(f, max(c, pc)) for (f, c), (_, pc) in zip(table, model.far_table, strict=True)]


def _balanced_cut(negatives: Sequence[np.ndarray], far: float) -> float:
    """The lowest cut at which the negatives' named share, averaged over the groups (each group
    weighing the same however many events it has), stays within ``far``."""
    candidates = np.unique(np.concatenate([n for n in negatives if len(n)] + [np.array([0.0, 1.0])]))
    lo, hi = 0, len(candidates) - 1

    def rate(cut: float) -> float:
        return float(np.mean([np.mean(n >= cut) for n in negatives if len(n)]))

    while lo < hi:  # the named share only falls as the cut rises
        mid = (lo + hi) // 2
        if rate(float(np.nextafter(candidates[mid], 2.0))) <= far:
            hi = mid
        else:
            lo = mid + 1
    return float(min(1.0, np.nextafter(candidates[lo], 2.0))) if rate(0.0) > far else 0.0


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
